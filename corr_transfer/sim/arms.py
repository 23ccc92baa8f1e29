"""Fixed-base arms with their tools: an xArm6 with a hook, an xArm6 with its gripper, a KUKA iiwa.

Stand-ins for the paper's UR-10 + Robotiq85 finger (hook), UR-10 + BarrettHand and
KUKA LBR4+ + BarrettHand. State is the arm's joint angles, in URDF joint names, plus
for grasping arms a 'gripper' dimension that is 0 (open) or 1 (closed), discretised
as in the paper. Grasping is simplified the common way: when the closed gripper
touches the cup, a fixed constraint holds the cup until the gripper opens.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from corr_transfer.sim.core import TimedReference, load_urdf

GRIPPER = "gripper"  # name of the open/closed state dimension


@dataclass(frozen=True)
class ArmSpec:
    urdf: str
    joints: tuple[int, ...]  # arm joint indices, in state order
    ee_link: int  # the flange link the tool is attached to
    seed: tuple[float, ...]  # a bent configuration IK starts from (IK ignores limits)
    tool: str  # 'hook', 'xarm_gripper' or 'fork'
    tcp: tuple[float, float, float]  # tool centre point in the flange frame
    forces: tuple[float, ...]
    gripper_joints: tuple[int, ...] = ()
    gripper_closed: float = 0.0
    flange_z: float = 0.0  # flange face along the ee link's z (where welded tools start)
    base: tuple[float, float, float] = (0.0, 0.0, 0.0)  # mount point on the table (the floor)
    # Added to every commanded tool yaw. The two-finger tools are symmetric under a half turn, so
    # this changes no grasp, only which wrist angle reaches it (see the KUKA's spec).
    tool_yaw_offset: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def has_gripper(self) -> bool:
        return self.tool in ("xarm_gripper", "fork")


XARM_SEED = (0.0, 0.2, -1.4, 0.0, 1.2, 0.0)
HOOK_SHANK = 0.12  # hook: a 1 cm rod down from the flange, then a 7 cm rod along the flange x
HOOK_ROD = 0.07

SPECS: dict[str, ArmSpec] = {
    "xarm_hook": ArmSpec(
        "xarm/xarm6_robot.urdf",
        (1, 2, 3, 4, 5, 6),
        6,
        XARM_SEED,
        "hook",
        (HOOK_ROD / 2, 0.0, HOOK_SHANK),
        (200, 200, 150, 100, 100, 60),
    ),
    "xarm_gripper": ArmSpec(
        "xarm/xarm6_with_gripper.urdf",
        (1, 2, 3, 4, 5, 6),
        6,
        XARM_SEED,
        "xarm_gripper",
        (0.0, 0.0, 0.16),
        (200, 200, 150, 100, 100, 60),
        gripper_joints=(8, 9, 10, 11, 12, 13),
        gripper_closed=0.85,
    ),
    # Experiment A: a plain vertical rod as the "end effector" drawing the path.
    "xarm_pen": ArmSpec(
        "xarm/xarm6_robot.urdf",
        (1, 2, 3, 4, 5, 6),
        6,
        XARM_SEED,
        "pen",
        (0.0, 0.0, HOOK_SHANK),
        (200, 200, 150, 100, 100, 60),
    ),
    "kuka": ArmSpec(
        "kuka_iiwa/model.urdf",
        (0, 1, 2, 3, 4, 5, 6),
        6,
        (0.0, 0.6, 0.0, -1.6, 0.0, 0.9, 0.0),
        "fork",
        (0.0, 0.0, 0.045 + 0.13),
        (300,) * 7,
        flange_z=0.045,
        # The iiwa cannot reach low points close to its own base: mount it back.
        base=(-0.25, 0.0, 0.0),
        # B's grasps face the robot (tool yaw about pi), which puts the iiwa's last joint at
        # -2.2 to beyond its -3.05 limit; clipped there, IK moved to another elbow branch
        # between neighbouring cup places (joint paths 0.38 rad apart, against 0.1-0.15 for
        # other neighbours), so no two demonstrations interpolated. A half turn keeps it mid-range.
        tool_yaw_offset=math.pi,
    ),
}


def tool_down(yaw: float) -> tuple[float, ...]:
    """Flange z pointing at the floor, turned by `yaw` about the vertical."""
    return tuple(pb.getQuaternionFromEuler([0.0, math.pi, yaw]))


class Arm:
    """One arm in one physics client: kinematic planning (IK) and position control."""

    def __init__(self, cid: int, spec: ArmSpec) -> None:
        self.cid = cid
        self.spec = spec
        self.body = load_urdf(spec.urdf, list(spec.base), useFixedBase=True, physicsClientId=cid)
        info = [pb.getJointInfo(self.body, j, physicsClientId=cid) for j in spec.joints]
        self.joint_names = tuple(i[1].decode() for i in info)
        self.lower = np.array([i[8] for i in info])
        self.upper = np.array([i[9] for i in info])
        self.tool_body: int | None = None
        if spec.tool == "hook":
            self.tool_body = self._weld_tool(self._hook_shapes())
        elif spec.tool == "pen":
            self.tool_body = self._weld_tool(self._hook_shapes()[:1])
        elif spec.tool == "fork":
            self.tool_body = self._weld_tool(self._fork_shapes())
        self.reference: TimedReference | None = None
        self.start_time = 0.0
        self.gripper_command = 0.0
        self.grasp: int | None = None  # constraint id while holding the cup
        self._hand_filtered = False
        self.cup: int | None = None
        self.home = self.ik_from_seed(np.array([0.3, 0.0, 0.3]), math.pi)
        self.reset_joints(self.home)

    # -- construction -----------------------------------------------------------------

    @property
    def dimensions(self) -> tuple[str, ...]:
        return self.joint_names + ((GRIPPER,) if self.spec.has_gripper else ())

    def _hook_shapes(self) -> list[tuple[list[float], list[float], tuple[float, ...]]]:
        z0 = self.spec.flange_z
        down = (0.0, 0.0, 0.0, 1.0)
        along_x = tuple(pb.getQuaternionFromEuler([0.0, math.pi / 2, 0.0]))
        # (half extents as [radius, length] for cylinders, position, orientation)
        return [
            ([0.005, HOOK_SHANK + 0.005], [0.0, 0.0, z0 + HOOK_SHANK / 2], down),
            ([0.005, HOOK_ROD], [HOOK_ROD / 2, 0.0, z0 + HOOK_SHANK], along_x),
        ]

    def _fork_shapes(self) -> list[tuple[list[float], list[float], tuple[float, ...]]]:
        z0 = self.spec.flange_z
        ident = (0.0, 0.0, 0.0, 1.0)
        # A palm and two fixed fingers 3 cm apart along the flange y: the "hand" that
        # closes by constraint (the 1 cm handle bar fits between the fingers).
        return [
            ([0.03, 0.03, 0.01], [0.0, 0.0, z0 + 0.01], ident),
            ([0.01, 0.005, 0.07], [0.0, 0.02, z0 + 0.02 + 0.07], ident),
            ([0.01, 0.005, 0.07], [0.0, -0.02, z0 + 0.02 + 0.07], ident),
        ]

    def _weld_tool(self, shapes: list[tuple[list[float], list[float], tuple[float, ...]]]) -> int:
        cid = self.cid
        kinds, cols, vis = [], [], []
        for half, pos, orn in shapes:
            cyl = len(half) == 2
            kinds.append(pb.GEOM_CYLINDER if cyl else pb.GEOM_BOX)
            cols.append((half, pos, orn))
        radii = [h[0] if len(h) == 2 else 0.0 for h, _, _ in cols]
        lengths = [h[1] if len(h) == 2 else 0.0 for h, _, _ in cols]
        halves = [h if len(h) == 3 else [0, 0, 0] for h, _, _ in cols]
        col = pb.createCollisionShapeArray(
            kinds,
            radii=radii,
            halfExtents=halves,
            lengths=lengths,
            collisionFramePositions=[c[1] for c in cols],
            collisionFrameOrientations=[c[2] for c in cols],
            physicsClientId=cid,
        )
        vis = pb.createVisualShapeArray(
            kinds,
            radii=radii,
            halfExtents=halves,
            lengths=lengths,
            visualFramePositions=[c[1] for c in cols],
            visualFrameOrientations=[c[2] for c in cols],
            physicsClientId=cid,
        )
        state = pb.getLinkState(self.body, self.spec.ee_link, computeForwardKinematics=True, physicsClientId=cid)
        body = pb.createMultiBody(0.05, col, vis, state[4], state[5], physicsClientId=cid)
        self._weld(body)
        for link in range(-1, pb.getNumJoints(self.body, physicsClientId=cid)):
            pb.setCollisionFilterPair(self.body, body, link, -1, 0, physicsClientId=cid)
        return body

    # -- kinematics -------------------------------------------------------------------

    def reset_joints(self, q: np.ndarray, gripper: float = 0.0) -> None:
        """Teleport the arm (and its welded tool) to `q`; for planning and for world resets."""
        for j, v in zip(self.spec.joints, q):
            pb.resetJointState(self.body, j, float(v), 0.0, physicsClientId=self.cid)
        for j in self.spec.gripper_joints:
            pb.resetJointState(self.body, j, gripper * self.spec.gripper_closed, 0.0, physicsClientId=self.cid)
        if self.tool_body is not None:
            state = pb.getLinkState(
                self.body, self.spec.ee_link, computeForwardKinematics=True, physicsClientId=self.cid
            )
            pb.resetBasePositionAndOrientation(self.tool_body, state[4], state[5], physicsClientId=self.cid)
        self.hold_position(q)

    def joint_positions(self) -> np.ndarray:
        states = pb.getJointStates(self.body, self.spec.joints, physicsClientId=self.cid)
        return np.array([s[0] for s in states])

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Tool centre point position and the flange rotation matrix, in the world."""
        state = pb.getLinkState(self.body, self.spec.ee_link, computeForwardKinematics=True, physicsClientId=self.cid)
        rot = np.array(pb.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        return np.array(state[4]) + rot @ np.array(self.spec.tcp), rot

    def ik(self, tcp: np.ndarray, yaw: float, seed: np.ndarray) -> np.ndarray:
        """Joint angles putting the tool centre at `tcp`, pointing down, turned by `yaw`.

        Starting from `seed` (the previous sample) keeps consecutive solutions on one
        branch, so a smooth Cartesian path gives a smooth joint path.
        """
        orn = tool_down(yaw + self.spec.tool_yaw_offset)
        rot = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        flange = np.asarray(tcp) - rot @ np.array(self.spec.tcp)
        q = np.asarray(seed, dtype=float)
        for _ in range(4):  # PyBullet's IK converges further when re-seeded from its own answer
            self.reset_joints(q)
            sol = pb.calculateInverseKinematics(
                self.body,
                self.spec.ee_link,
                flange.tolist(),
                orn,
                maxNumIterations=200,
                residualThreshold=1e-6,
                physicsClientId=self.cid,
            )
            q = np.clip(np.array(sol[: len(self.spec.joints)]), self.lower, self.upper)
        self.reset_joints(q)
        return q

    def ik_from_seed(self, tcp: np.ndarray, yaw: float) -> np.ndarray:
        return self.ik(tcp, yaw, np.array(self.spec.seed))

    def plan(self, waypoints: np.ndarray) -> np.ndarray:
        """Joint states (T, D) for Cartesian samples (T, 5): tcp x, y, z, tool yaw, gripper."""
        q = self.ik_from_seed(waypoints[0, :3], waypoints[0, 3])
        out = []
        for row in waypoints:
            q = self.ik(row[:3], row[3], q)
            if self.spec.has_gripper:
                out.append(np.append(q, 1.0 if row[4] > 0.5 else 0.0))
            else:
                out.append(q.copy())
        return np.array(out)

    # -- control ----------------------------------------------------------------------

    def state(self) -> np.ndarray:
        q = self.joint_positions()
        if self.spec.has_gripper:
            return np.append(q, 1.0 if self.gripper_command > 0.5 else 0.0)
        return q

    def hold_position(self, q: np.ndarray) -> None:
        n = len(self.spec.joints)
        pb.setJointMotorControlArray(
            self.body,
            list(self.spec.joints),
            pb.POSITION_CONTROL,
            targetPositions=[float(v) for v in q[:n]],
            targetVelocities=[0.0] * n,
            forces=list(self.spec.forces),
            physicsClientId=self.cid,
        )

    def set_command(self, times: np.ndarray, states: np.ndarray, now: float) -> None:
        states = np.asarray(states, dtype=float)
        if states.shape[1] != len(self.dimensions):
            raise ValueError(
                f"arm expects {len(self.dimensions)} state dimensions {self.dimensions}, got {states.shape[1]}"
            )
        self.reference = TimedReference(times, states)
        self.start_time = now

    def control(self, now: float) -> None:
        """Position control along the reference, with its rate as velocity feed-forward."""
        if self.reference is None:
            return
        t = now - self.start_time
        target = self.reference.at(t)
        rate = self.reference.velocity(t)
        n = len(self.spec.joints)
        q = np.clip(target[:n], self.lower, self.upper)
        pb.setJointMotorControlArray(
            self.body,
            list(self.spec.joints),
            pb.POSITION_CONTROL,
            targetPositions=q.tolist(),
            targetVelocities=rate[:n].tolist(),
            forces=list(self.spec.forces),
            positionGains=[0.2] * n,
            velocityGains=[1.0] * n,
            physicsClientId=self.cid,
        )
        if self.spec.has_gripper:
            self._gripper(float(target[n]))

    def _gripper(self, command: float) -> None:
        closed = command > 0.5
        self.gripper_command = 1.0 if closed else 0.0
        if self.spec.gripper_joints:
            goal = self.spec.gripper_closed if closed else 0.0
            pb.setJointMotorControlArray(
                self.body,
                list(self.spec.gripper_joints),
                pb.POSITION_CONTROL,
                targetPositions=[goal] * len(self.spec.gripper_joints),
                forces=[20.0] * len(self.spec.gripper_joints),
                physicsClientId=self.cid,
            )
        if closed and self.grasp is None and self.cup is not None and self.touching_cup():
            self._attach()
        elif not closed and self.grasp is not None:
            pb.removeConstraint(self.grasp, physicsClientId=self.cid)
            self.grasp = None
        elif not closed and self._hand_filtered and not self.touching_cup(0.02):
            self._filter_hand(True)  # the hand has left the cup: let them collide again

    def _hand_links(self) -> list[tuple[int, int]]:
        if self.tool_body is not None:
            return [(self.tool_body, -1)]
        return [(self.body, link) for link in (self.spec.ee_link,) + self.spec.gripper_joints]

    def _filter_hand(self, collide: bool) -> None:
        # While held, the cup rides on the constraint alone: finger contacts would fight it.
        for body, link in self._hand_links():
            pb.setCollisionFilterPair(body, self.cup, link, -1, int(collide), physicsClientId=self.cid)
        self._hand_filtered = not collide

    def touching_cup(self, margin: float = 0.01) -> bool:
        """Whether the hand is within `margin` of the cup (fingers for the xArm gripper)."""
        if self.tool_body is not None:
            return bool(pb.getClosestPoints(self.tool_body, self.cup, margin, physicsClientId=self.cid))
        return any(
            pb.getClosestPoints(self.body, self.cup, margin, linkIndexA=link, physicsClientId=self.cid)
            for link in self.spec.gripper_joints
        )

    def _attach(self) -> None:
        assert self.cup is not None  # called only while touching the cup
        # Hold the cup where it is now, relative to the flange.
        self.grasp = self._weld(self.cup)
        self._filter_hand(False)

    def _weld(self, child: int) -> int:
        """Fix `child` (a base) to the flange where it is now.

        Constraint frames are relative to the centres of mass, not the URDF link frames.
        """
        ee = pb.getLinkState(self.body, self.spec.ee_link, computeForwardKinematics=True, physicsClientId=self.cid)
        pos, orn = pb.getBasePositionAndOrientation(child, physicsClientId=self.cid)
        inv_pos, inv_orn = pb.invertTransform(ee[0], ee[1])
        rel_pos, rel_orn = pb.multiplyTransforms(inv_pos, inv_orn, pos, orn)
        cons = pb.createConstraint(
            self.body,
            self.spec.ee_link,
            child,
            -1,
            pb.JOINT_FIXED,
            [0, 0, 0],
            rel_pos,
            [0, 0, 0],
            rel_orn,
            physicsClientId=self.cid,
        )
        pb.changeConstraint(cons, maxForce=2000, erp=0.9, physicsClientId=self.cid)
        return cons

    @property
    def bodies(self) -> tuple[int, ...]:
        return (self.body,) + ((self.tool_body,) if self.tool_body is not None else ())
