"""The mobile base: a Husky (standing in for the paper's Pioneer 3-DX) with a pushing cradle.

State is (x, y, yaw) of the base footprint. A commanded trajectory is a timed list of
poses (what a nav_msgs/Path carries); a unicycle pose-tracking controller turns it
into wheel velocities. The Husky is skid-steered: it skids when it turns, so the
controller closes the loop on the measured pose rather than trusting the wheels.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as pb

from corr_transfer.sim.core import TimedReference, load_urdf, wrap_angle, yaw_quaternion

HUSKY_URDF = "husky/husky.urdf"
WHEELS = (2, 3, 4, 5)  # front_left, front_right, rear_left, rear_right
LEFT, RIGHT = (2, 4), (3, 5)
WHEEL_RADIUS = 0.17775
# Skid steering needs more differential wheel speed than the geometric track (0.57 m)
# suggests; the controller corrects the rest.
EFFECTIVE_TRACK = 1.5  # measured: 0.9 gave 0.6 of the commanded turn rate
WHEEL_FORCE = 200.0  # the URDF says 0, which would leave the wheels limp
FOOTPRINT_Z = 0.0  # the footprint frame is on the floor
# Front of the cradle's back plate, in the footprint frame (the wheels reach x = 0.52).
CRADLE_FRONT = 0.57
WHEEL_FRICTION = 1.0  # the URDF value; 0.5 did not help turning and hurt replays
LOOKAHEAD = 0.3  # s
MAX_SPEED = 0.6  # m/s at the rim
MAX_TURN = 1.5  # rad/s
CMD_VEL_TIMEOUT = 0.5  # s without a velocity command before the base stops


class MobileBase:
    """A Husky in one physics client, with a low V-shaped cradle welded on its front.

    The cradle sits under the chassis height (a mug would pass under the bare chassis)
    and keeps a pushed cup centred in front of the robot.
    """

    def __init__(self, cid: int, pose: tuple[float, float, float]) -> None:
        self.cid = cid
        x, y, yaw = pose
        self.body = load_urdf(HUSKY_URDF, [x, y, FOOTPRINT_Z + 0.005], yaw_quaternion(yaw), physicsClientId=cid)
        self.cradle = self._weld_cradle()
        for j in WHEELS:
            # Wheel grip (see WHEEL_FRICTION).
            pb.changeDynamics(self.body, j, lateralFriction=WHEEL_FRICTION, physicsClientId=cid)
            pb.setJointMotorControl2(
                self.body, j, pb.VELOCITY_CONTROL, targetVelocity=0.0, force=WHEEL_FORCE, physicsClientId=cid
            )
        self.reference: TimedReference | None = None
        self.start_time = 0.0
        # Velocity mode (a base driver's cmd_vel): (v m/s, w rad/s, time received); stops
        # CMD_VEL_TIMEOUT s after the last command, as real drivers do when commands stop.
        self.velocity: tuple[float, float, float] | None = None
        self.gains = (2.0, 4.0, 3.0)  # along-track (1/s), cross-track (1/m), heading (1/s)

    def _weld_cradle(self) -> int:
        cid = self.cid
        # A back plate and two wings opening forward at 40 degrees; 1-9 cm above the floor.
        half_h = 0.04
        z = 0.05 - FOOTPRINT_Z
        wing = 0.08
        ang = math.radians(40)
        shapes = [([0.01, 0.04, half_h], [CRADLE_FRONT + 0.01, 0.0, z], 0.0)]
        for side in (1, -1):
            cx = CRADLE_FRONT + 0.5 * wing * math.sin(ang)
            cy = side * (0.04 + 0.5 * wing * math.cos(ang))
            shapes.append(([0.01, wing / 2, half_h], [cx, cy, z], -side * ang))
        col = pb.createCollisionShapeArray(
            [pb.GEOM_BOX] * 3,
            halfExtents=[s[0] for s in shapes],
            collisionFramePositions=[s[1] for s in shapes],
            collisionFrameOrientations=[yaw_quaternion(s[2]) for s in shapes],
            physicsClientId=cid,
        )
        vis = pb.createVisualShapeArray(
            [pb.GEOM_BOX] * 3,
            halfExtents=[s[0] for s in shapes],
            visualFramePositions=[s[1] for s in shapes],
            visualFrameOrientations=[yaw_quaternion(s[2]) for s in shapes],
            physicsClientId=cid,
        )
        pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=cid)
        body = pb.createMultiBody(0.5, col, vis, pos, orn, physicsClientId=cid)
        pb.createConstraint(
            self.body, -1, body, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=cid
        )
        # The cradle is part of the robot: let it not fight the chassis it is welded to.
        for link in range(-1, pb.getNumJoints(self.body, physicsClientId=cid)):
            pb.setCollisionFilterPair(self.body, body, link, -1, 0, physicsClientId=cid)
        return body

    @property
    def bodies(self) -> tuple[int, ...]:
        return (self.body, self.cradle)

    def pose(self) -> tuple[float, float, float]:
        pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=self.cid)
        return float(pos[0]), float(pos[1]), float(pb.getEulerFromQuaternion(orn)[2])

    def state(self) -> np.ndarray:
        return np.array(self.pose())

    def set_command(self, times: np.ndarray, states: np.ndarray, now: float) -> None:
        states = np.asarray(states, dtype=float).copy()
        states[:, 2] = np.unwrap(states[:, 2])
        self.reference = TimedReference(times, states)
        self.start_time = now
        self.velocity = None

    def set_velocity(self, v: float, w: float, now: float) -> None:
        """Drive at forward speed v (m/s) and yaw rate w (rad/s) from `now` on, as a
        differential-drive base driver does with a Twist; replaces any trajectory."""
        self.reference = None
        self.velocity = (float(v), float(w), float(now))

    def control(self, now: float) -> None:
        """Kanayama-style tracking of the reference pose at time `now` (or the velocity command)."""
        if self.velocity is not None:
            v, w, since = self.velocity
            if now - since > CMD_VEL_TIMEOUT:
                v = w = 0.0
            self._drive(v, w)
            return
        if self.reference is None:
            self._drive(0.0, 0.0)
            return
        # Track the reference a little ahead: the skid-steered base lags by about this much,
        # and without it a replayed recording would lag twice and cut corners into the cup.
        t = now - self.start_time + LOOKAHEAD
        ref = self.reference.at(t)
        rate = self.reference.velocity(t)
        xr, yr, thr = ref
        # Reference speed is the reference displacement along the reference heading.
        vr = rate[0] * math.cos(thr) + rate[1] * math.sin(thr)
        wr = rate[2]
        x, y, th = self.pose()
        dx, dy = xr - x, yr - y
        ex = math.cos(th) * dx + math.sin(th) * dy
        ey = -math.sin(th) * dx + math.cos(th) * dy
        eth = wrap_angle(thr - th)
        kx, ky, kth = self.gains
        if t > self.reference.duration + 0.5 + LOOKAHEAD and math.hypot(dx, dy) < 0.01:
            self._drive(0.0, 0.0)  # settled at the end: stop instead of dithering
            return
        v = vr * math.cos(eth) + kx * ex
        # Steer towards the path: aim off the reference heading in proportion to the
        # cross-track error (only while moving; turning on the spot just skids).
        moving = min(1.0, abs(vr) / 0.05)
        aim = thr + math.copysign(1.0, vr) * math.atan(ky * ey) * moving
        w = wr + kth * wrap_angle(aim - th)
        self._drive(v, w)

    def _drive(self, v: float, w: float) -> None:
        v = min(max(float(v), -MAX_SPEED), MAX_SPEED)  # not np.clip: ~10 us a call, twice a physics step
        w = min(max(float(w), -MAX_TURN), MAX_TURN)
        left = (v - w * EFFECTIVE_TRACK / 2) / WHEEL_RADIUS
        right = (v + w * EFFECTIVE_TRACK / 2) / WHEEL_RADIUS
        for j in LEFT:
            pb.setJointMotorControl2(
                self.body, j, pb.VELOCITY_CONTROL, targetVelocity=left, force=WHEEL_FORCE, physicsClientId=self.cid
            )
        for j in RIGHT:
            pb.setJointMotorControl2(
                self.body, j, pb.VELOCITY_CONTROL, targetVelocity=right, force=WHEEL_FORCE, physicsClientId=self.cid
            )
