"""transfer_node's conditioning flow, the one path of ~/condition, online mode and
~/condition_observations: condition the model on the held observations, check each target's trajectory
(joint limits; spliced onto where its controller's reference is; velocity limits; what a
joint_trajectory_controller accepts) and send it everywhere it goes (controller_outputs); and the control
tick that drives the bases and grippers along what was sent.

A part of TransferNode (a mixin: its methods use the node's state, made in TransferNode.__init__).
"""

from __future__ import annotations

import time

import numpy as np

from corr_transfer.data.approach import check_velocities, hold, splice
from corr_transfer.data.conditioning import nearest_indices, parse_phases, parse_weights
from corr_transfer.data.jtc import ActiveTrajectory, ReceivedTrajectory, check_received
from corr_transfer.data.limits import check_trajectory
from corr_transfer.model.correspondence import ConditioningError, blend_text, generate_from
from corr_transfer.nodes.observation_streams import spread
from corr_transfer.nodes.transfer_parameters import NAME
from corr_transfer.robots import Robot


def prediction(trajectory, origin: float):
    """A reference sampler that is the prediction itself (times after `origin`): for a target whose state is
    unknown and not required, the trajectory then starts at the prediction."""

    def sample(t: float):
        rel = np.clip(t - origin, trajectory.times[0], trajectory.times[-1])
        pos = np.array(
            [np.interp(rel, trajectory.times, trajectory.mean[:, d]) for d in range(trajectory.mean.shape[1])]
        )
        return pos, np.zeros_like(pos), np.zeros_like(pos)

    return sample


class TransferConditioning:
    """TransferNode's conditioning, checks and sending."""

    def _current_state(self, robot: Robot) -> tuple[np.ndarray | None, str]:
        """The target's current state, or None and why it is not known."""
        entry = self._current.get(robot.name)
        topic = robot.current_state_topic
        if entry is None:
            sub = self._target_subs.get(robot.name)
            quiet = sub is not None and sub[1].get_publisher_count() == 0
            hint = ""
            if quiet:
                hint = " (nothing publishes on it" + (
                    "; ros2_control's joint_state_broadcaster publishes /joint_states: name it as the robot "
                    "set's joint_state_topic)"
                    if "joint_state_topic" in robot.kind_spec.fields and not robot.joint_state_topic
                    else ")"
                )
            return None, f"no current state of '{robot.name}' on {topic} yet{hint}"
        if entry.frame and entry.frame != robot.frame_id:  # a Path in one frame, a position in another
            return None, (
                f"the odometry of '{robot.name}' on {topic} is in frame '{entry.frame}', its Path in "
                f"'{robot.frame_id}' (the robot set's frame_id)"
            )
        age = self._now() - entry.stamp
        if 0 < self.max_state_age < age:
            return None, (
                f"the current state of '{robot.name}' on {topic} is {age:.2f} s old "
                f"(max_state_age {self.max_state_age:g} s)"
            )
        return entry.state, ""

    def _reference(self, robot: Robot):
        """(sampler of where the target's controller reference is, whether that is its current state, why
        the current state is unknown or ''): the last trajectory sent to it, as its controller samples it,
        else a hold at its current state; None when the current state is unknown and required (a robot
        that says nothing may not be there, or not be where the last trajectory put it), or unknown and
        nothing was sent."""
        state, why = self._current_state(robot)
        if state is None and self.require_current_state:
            return None, False, why
        sent = self._sent.get(robot.name)
        if sent is not None:
            return sent, False, ""  # an ActiveTrajectory: splice samples it at all its times at once
        if state is None:
            return None, False, why
        return hold(state), True, ""

    def _not_active(self) -> str:
        why = f"{NAME} is {self.lifecycle}" + (f" ({self.model_error})" if self.model_error else "")
        return why + ": activate it (lifecycle transitions configure, activate) to condition"

    def condition(self, online: bool = False) -> tuple[bool, str]:
        """Condition on the held observations and publish; (success, what was done or why not)."""
        if self.lifecycle != "active":
            return False, self._not_active()
        model = self.model
        if model is None or self.model_error:
            return False, self.model_error or "no model loaded"
        held = [s for s in self._streams.values() if len(s.buffer)]
        if not held:
            skipped = self._counts.skipped
            extra = f" ({skipped} message(s) skipped as unusable; last: {self._counts.last_skip})" if skipped else ""
            watched = " or ".join(f"'{s.robot.name}' on {s.robot.state_topic}" for s in self._streams.values())
            return False, (f"no observations of {watched or 'any source'} since the last reset" + extra)
        start = time.perf_counter()
        try:
            wanted = parse_phases(self.condition_phases)
            weights = parse_weights(self.source_weights, "source_weights")
        except ValueError as exc:
            return False, str(exc)
        observations, used = {}, []
        for stream in held:  # each source on its own time line, bounded alone
            name, (elapsed, states) = stream.robot.name, stream.buffer.arrays()
            phases = model.phase_of(name, elapsed)
            idx = nearest_indices(phases, wanted)
            keep = spread(len(idx), self.max_conditioning)
            if keep is not None:
                idx = idx[keep]
            observations[name] = (phases[idx], states[idx])
            span = f"phase {phases[0]:.2f}..{phases[-1]:.2f}"
            used.append(f"{len(idx)} of {len(stream.buffer)} observation(s) of '{name}' ({span})")
        blend = {n: w for n, w in weights.items() if n in observations} if weights and len(held) > 1 else None
        try:
            trajectories = generate_from(
                model,
                observations,
                max(2, self.points),
                blend,
                targets=[r.name for r in self._targets()],
                knots=self.decode_knots,
            )
        except ConditioningError as exc:
            return False, f"cannot condition: {exc}"
        if len(held) > 1:
            used[-1] += f" ({blend_text(observations, blend, 'source_weights')})"
        silent = [f"'{n}'" for n, s in self._streams.items() if not len(s.buffer)]
        if silent:
            used[-1] += f" (none of {', '.join(silent)} since the last reset: left out)"
        # Where the prediction's time line starts (origin) and the message's stamp: each republication is
        # stamped now and spliced onto the last trajectory, on the time line of the first publication (or
        # of the source's first observation), so the targets keep one time line without a step.
        now = self._now()
        if online and self.online_start == "first_observation":
            origin, stamp = min(float(s.t0) for s in held), now
        elif self._online_origin is not None:  # also ~/condition after online publications: the same run
            origin, stamp = self._online_origin, now
        else:
            origin = stamp = now + self.start_delay
            if online:
                self._online_origin = origin
        _, published, notes = self._check_and_send(self._targets(), trajectories, origin, stamp)
        took = self._count_conditioning(start)
        self._dirty = False
        text = (
            f"conditioned on {', '.join(used)} in {took:.1f} ms; "
            + (f"published {'; '.join(published)}" if published else "published nothing")
            + (f"; {'; '.join(notes)}" if notes else "")
        )
        self._counts.last_result = text
        return bool(published), text

    def _check_and_send(
        self, targets: list[Robot], trajectories: dict, origin: float, stamp: float, publish: bool = True
    ) -> tuple[dict, list[str], list[str]]:
        """Each target's generated trajectory (its times after `origin`) checked and spliced (`_checked`)
        into a trajectory stamped `stamp` and, with `publish`, sent everywhere it goes, unless nothing
        would receive it: the one path of ~/condition, online mode and ~/condition_observations. Returns
        ({robot: (trajectory to send or None, notes)}, [what was published / would be sent], [notes
        prefixed by the robot])."""
        outcomes, published, notes = {}, [], []
        for target in targets:
            trajectory = trajectories.get(target.name)
            if trajectory is None:
                continue
            trajectory, said, reference = self._checked(target, trajectory, origin, stamp)
            if trajectory is not None and publish:
                unready = self._outputs.unready(target)
                if unready:
                    trajectory, said = None, said + [f"not sent: {unready}"]
            outcomes[target.name] = (trajectory, said)
            notes += [f"{target.name} {note}" for note in said]
            if trajectory is None:
                if publish:
                    self._last_outputs[target.name] = said[-1]
                continue
            shape = (
                f"{len(trajectory.times)} points over {trajectory.duration:.2f} s, mean std "
                f"{float(np.mean(trajectory.std)):.3g}"
            )
            if publish:
                where = self._publish_trajectory(target, trajectory, stamp)
                self._remember(target, trajectory, stamp, reference)
                self._last_outputs[target.name] = f"published on {where}"
                published.append(f"{target.name} on {where} ({shape})")
            else:
                published.append(f"{target.name} ({shape})")
        return outcomes, published, notes

    def _remember(self, robot: Robot, trajectory, stamp: float, reference) -> None:
        """Keep what was sent as the controller will sample it: it arrives about now, from the reference."""
        now = self._now()
        received = ReceivedTrajectory(
            stamp, trajectory.times, trajectory.mean, trajectory.velocities, trajectory.accelerations
        )
        self._sent[robot.name] = ActiveTrajectory(received, now, reference(now))

    def _count_conditioning(self, start: float) -> float:
        """Count a conditioning that began at perf_counter() `start`; returns its duration (ms)."""
        return self._counts.count_conditioning(start, self._now())

    def _checked(self, robot: Robot, trajectory, origin: float, stamp: float):
        """(the trajectory to send or None, [what was changed, or last, why it was refused], the reference
        it starts from). The prediction is checked against the joint limits, then spliced onto where the
        controller's reference will be at its first point (`_reference`; data/approach.py `splice`), then
        checked against the velocity limits, and against what a joint_trajectory_controller accepts."""
        check = check_trajectory(robot, trajectory, self.limit_policy)
        if check.refused:
            return None, [check.note], None
        notes = [check.note] if check.note else []
        reference, from_state, why = self._reference(robot)
        if reference is None:
            if self.require_current_state:
                return None, notes + [f"refused: {why} (require_current_state)"], None
            notes.append(f"starts at the generated start, unchecked: {why}")
            reference = prediction(check.trajectory, origin)
        spliced = splice(
            robot, check.trajectory, origin, stamp, reference, self.lead_time, self.approach_time, from_state
        )
        if spliced.trajectory is None:
            return None, notes + [spliced.note], None
        if spliced.note:
            notes.append(spliced.note)
        out = spliced.trajectory
        too_fast = check_velocities(robot, out)
        if too_fast:
            return None, notes + [too_fast + f" (approach_time {self.approach_time:g} s)"], None
        received = ReceivedTrajectory(stamp, out.times, out.mean, out.velocities, out.accelerations)
        rejected = check_received(received, robot.state_size)
        if rejected:  # a bug here, not a bad input: never send what the controller would drop
            return None, notes + [f"refused: a joint_trajectory_controller would reject it: {rejected}"], None
        return out, notes, reference

    def _publish_trajectory(self, robot: Robot, trajectory, start_seconds: float) -> str:
        """Send one target's trajectory everywhere it goes (a base's to its tracker); where, for the response."""
        return ", ".join(self._outputs.publish(robot, trajectory, start_seconds))

    def _control_tick(self) -> None:
        """One velocity command per tracked base, from its latest odometry, and a gripper goal where a
        gripper's learned value has moved on along its trajectory (while active)."""
        if self.lifecycle != "active":
            return
        now = self._now()
        self._bases.tick(now, self.robot_set, self._current, self.odom_timeout)
        for name, sent in self._sent.items():
            robot = self.robot_set[name] if self.robot_set is not None and name in self.robot_set else None
            grippers = self._outputs.grippers(robot) if robot is not None else []
            if grippers:
                position = sent.sample(now)[0]
                for controller in grippers:
                    self._outputs.grip(robot, controller, position[robot.joints.index(controller.joints[0])])
