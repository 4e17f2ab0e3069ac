"""``Executor``: a ``Robot`` made of a controller (``Driver``), an arm's kinematics and the safety envelope.

Every motion goes the same way, for the simulator and for a real arm over ROS:

1. plan it (``hw.arm_motion``: IK, timing, the rod tip of every waypoint by forward kinematics);
2. check it (``hw.safety.check``): a violation ends the push ``rejected`` and nothing is sent;
3. send the joint trajectory, then watch it at the driver's rate until it ends:
   - no fresh joint state for ``watchdog_s`` (or the link drops): stop, ``comms_lost``;
   - the driver reports a protective stop: ``protective_stop`` (only ``recover()`` clears it);
   - the driver has a heartbeat (`robots.interface.Heartbeat`, over ROS): sent every poll;
   - the driver knows its link (`LinkStatus`): a link that drops ends it ``comms_lost``;
   - the controller refuses it after it was sent (`TrajectoryRefusal`, over ROS): stop, ``rejected``;
   - the force, tared when the rod is above the start and filtered over ``force_filter_s``,
     exceeds ``force_limit``: stop, lift the rod straight up, ``force_stop``;
   - the arm has not arrived (every joint within ``ARRIVED_RAD`` of the last waypoint) by the
     deadline (planned duration times ``deadline_factor`` plus ``deadline_margin_s``): stop,
     ``timeout``;
4. report what happened (``PushReport``: status, reason, peak force, duration, joints executed).

``stop()`` is always allowed and never raises; leaving the ``with`` block on an exception (a
Ctrl-C included) stops the arm first.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from hw import safety
from hw.arm_motion import Kinematics
from robots import description
from robots.interface import (
    CameraPoseSource,
    Driver,
    Heartbeat,
    LinkStatus,
    NotConnected,
    Plan,
    PointCloud,
    PushCommand,
    PushReport,
    PushStatus,
    RobotError,
    RobotState,
    SafetyViolation,
    StaleData,
    TrajectoryRefusal,
)

__all__ = ["LOOK_AT", "Executor"]

LOOK_AT = (0.6, 0.0, 0.03)  # where the camera looks from every viewpoint (the table's centre)
STALL_S = 2.0  # wall seconds without the driver's clock moving: the driver is gone
ARRIVED_RAD = 0.02  # a motion is done when its time is up and every joint is this close to the end


class Executor:
    """The ``Robot`` of ``miil live`` (module docstring).

    What the driver can do beyond ``Driver`` it declares (``robots.interface``'s optional
    abilities), and the executor asks once, here, with ``isinstance``: ``Heartbeat``,
    ``LinkStatus`` (without it: always linked), ``TrajectoryRefusal`` (without it: a controller
    that refuses only by raising ``SafetyViolation`` from ``send_trajectory``) and
    ``CameraPoseSource`` (without it: the camera pose from the kinematics).

    ``arm``: the arm's description (``robots.description.Arm``, a known name such as ``"ur5e"``, or
    a path to its MJCF; default the PA-10, or that of ``kinematics`` when given). The kinematics and
    the default envelope (``safety.default_limits(arm=...)``) are the arm's; given ``limits`` and
    ``kinematics`` must have its number of joints (``ValueError`` otherwise), and so must the
    driver's joint states (checked on ``connect``).
    """

    def __init__(
        self, driver: Driver, *, limits: safety.Limits | None = None, kinematics: Kinematics | None = None,
        look_at=LOOK_AT, poll_s: float = 0.002, connect_timeout_s: float = 10.0, cancel=None, arm=None,
    ):  # fmt: skip
        self.driver = driver
        # A driver with a heartbeat (over ROS) is told from the watch loop that the planner is alive.
        self._beat = driver.heartbeat if isinstance(driver, Heartbeat) else (lambda: None)
        self._link = driver if isinstance(driver, LinkStatus) else None
        refusal = driver.trajectory_refused if isinstance(driver, TrajectoryRefusal) else None
        self._refusal = refusal or (lambda: "")
        self._camera_pose = (
            driver.camera_pose if isinstance(driver, CameraPoseSource) else (lambda stamp: None)
        )
        if arm is None:
            arm = kinematics.arm if kinematics is not None else "pa10"
        self.description = description.load(arm)  # the arm's (robots.description.Arm)
        self.kinematics = kinematics or Kinematics(arm=self.description)
        self.limits = limits or safety.default_limits(arm=self.description)
        n = self.description.num_joints
        if self.kinematics.num_joints != n or self.limits.num_joints != n:
            raise ValueError(
                f"the arm {self.description.name!r} has {n} joints, but the kinematics have "
                f"{self.kinematics.num_joints} and the safety limits {self.limits.num_joints}"
            )
        self.look_at = tuple(float(x) for x in look_at)
        self.poll_s = poll_s
        self.connect_timeout_s = connect_timeout_s
        self._connected = False
        # Set (by a signal handler, another thread) to interrupt the motion under way: the arm is
        # stopped and KeyboardInterrupt raised from the watch loop, a safe point to raise from.
        self.cancel = cancel if cancel is not None else threading.Event()

    # -- lifetime ----------------------------------------------------------------------------
    def connect(self) -> None:
        """Connects the driver and waits until it is linked and has sent a first joint state.

        Raises:
          NotConnected: no joint state within ``connect_timeout_s`` s (or the driver's own
            ``NotConnected`` from ``driver.connect()``).
        """
        self.driver.connect()
        deadline = time.monotonic() + self.connect_timeout_s
        while not (self._linked() and self.driver.joint_state()[1] > 0.0):
            if time.monotonic() > deadline:
                raise NotConnected(f"no joint state from the arm within {self.connect_timeout_s} s")
            time.sleep(0.01)
        joints = np.asarray(self.driver.joint_state()[0])
        arm = self.description
        if joints.shape != (arm.num_joints,):
            self.driver.close()
            raise RobotError(
                f"the driver's joint state has shape {joints.shape}, but the arm {arm.name!r} has "
                f"{arm.num_joints} joints ({', '.join(arm.joint_names)}): is `arm` the arm the "
                "driver drives?"
            )
        self._connected = True

    def close(self) -> None:
        """Stops the arm (if it was connected) and closes the driver."""
        if self._connected:
            self.stop()
        self.driver.close()
        self._connected = False

    def __enter__(self) -> Executor:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is not None:
            self.stop()
        self.close()

    # -- state -------------------------------------------------------------------------------
    def _linked(self) -> bool:
        return self._link is None or bool(self._link.connected)

    def state(self) -> RobotState:
        """The arm now: ``RobotState`` with the joints (J,) rad, the wrench (6,) N and N m, and
        ``ok`` when the link is up, the joint state is at most ``watchdog_s`` old on the driver's
        clock and no protective stop is on.

        Raises:
          NotConnected: the driver has no joint state or wrench yet.
        """
        joints, stamp = self.driver.joint_state()
        wrench, _ = self.driver.wrench()
        protective = self.driver.protective_stop()
        fresh = self.driver.now() - stamp <= self.limits.watchdog_s
        return RobotState(
            joints=joints,
            wrench=wrench,
            ok=self._linked() and fresh and not protective,
            stamp=stamp,
            protective_stop=protective,
        )

    def stop(self) -> None:
        """Holds the arm where it is; safe to call at any time, any number of times."""
        try:
            self.driver.stop()
        except Exception:  # noqa: BLE001 (stop must never raise; a dead link cannot move the arm either)
            pass

    def recover(self) -> None:
        """Clears a protective stop (explicit: nothing calls this automatically)."""
        self.driver.recover()

    def _fresh_joints(self) -> np.ndarray:
        if not self._linked():
            raise NotConnected("the link to the arm is down")
        joints, stamp = self.driver.joint_state()
        if self.driver.now() - stamp > self.limits.watchdog_s:
            raise StaleData(f"the last joint state is {self.driver.now() - stamp:.3f} s old")
        return joints

    # -- motions -----------------------------------------------------------------------------
    def check(self, push: PushCommand) -> str:
        """Why ``execute(push)`` would refuse ``push`` from the arm's joints now, or ``""`` if it
        would send it: the same plan and envelope as ``execute`` (``"rule: reason"``, ``"ik: ..."``
        for an unreachable waypoint), nothing sent. ``execute`` checks again before it moves.

        Raises:
          RobotError: no fresh joint state (the link is down or stale).
        """
        verdict = safety.check_push(push, self.limits)
        if verdict.ok:
            plan = self.kinematics.plan_push(push, self._fresh_joints())
            verdict = safety.check(push, plan, self.limits)
        return "" if verdict.ok else f"{verdict.rule}: {verdict.reason}"

    def execute(self, push: PushCommand) -> PushReport:
        """Plans, checks and executes ``push`` (module docstring); never raises for a bad push."""
        if self.driver.protective_stop():
            return PushReport(PushStatus.PROTECTIVE_STOP, "the arm is in a protective stop; call recover()")
        try:
            q0 = self._fresh_joints()
        except RobotError as e:
            return PushReport(PushStatus.COMMS_LOST, str(e))
        verdict = safety.check_push(push, self.limits)
        if not verdict.ok:
            return PushReport(PushStatus.REJECTED, f"{verdict.rule}: {verdict.reason}")
        plan = self.kinematics.plan_push(push, q0)
        verdict = safety.check(push, plan, self.limits)
        if not verdict.ok:
            return PushReport(PushStatus.REJECTED, f"{verdict.rule}: {verdict.reason}")
        return self._follow(plan, watch_force=True)

    def move_to(self, joints: np.ndarray) -> PushReport:
        """A checked joint-space move (camera viewpoints); raises ``SafetyViolation`` if refused and
        ``ValueError`` for a target that is not J finite joint angles (J: the arm's joints)."""
        target = np.asarray(joints, float)
        n = self.description.num_joints
        if target.shape != (n,) or not np.all(np.isfinite(target)):
            raise ValueError(
                f"move_to needs {n} finite joint angles (rad); got shape {target.shape}"
                + ("" if target.shape != (n,) else f" with non-finite values {target.tolist()}")
            )
        plan = self.kinematics.move_to(self._fresh_joints(), target)
        verdict = safety.check_motion(plan, self.limits)
        if not verdict.ok:
            raise SafetyViolation(f"move refused: {verdict.rule}: {verdict.reason}")
        return self._follow(plan, watch_force=False)

    def observe(self, views) -> PointCloud:
        """Moves the camera to each position of ``views`` (V, 3), looking at ``look_at``, and
        returns the clouds in the base frame."""
        views = np.asarray(views, float)
        if views.ndim != 2 or views.shape[1] != 3 or not np.all(np.isfinite(views)):
            raise ValueError(f"views must be finite camera positions (V, 3); got shape {views.shape}")
        out = []
        for position in views:
            q, reached = self.kinematics.view_joints(tuple(position), self.look_at)
            if not reached:
                raise SafetyViolation(f"camera viewpoint {position.tolist()} is not reachable")
            report = self.move_to(q)
            if report.status is not PushStatus.DONE:
                raise RobotError(f"moving to viewpoint {position.tolist()} ended {report.status.value}: "
                                 f"{report.reason}")  # fmt: skip
            points, colors, valid, stamp = self.driver.cloud(after=self.driver.now())
            joints, _ = self.driver.joint_state()
            # A driver that knows where its camera was (RosDriver from /tf) says so; else the kinematics.
            pose = self._camera_pose(stamp)
            pose = self.kinematics.camera_pose(joints) if pose is None else np.asarray(pose, float)
            out.append((np.asarray(points, float) @ pose[:3, :3].T + pose[:3, 3], colors, valid, pose, stamp))
        points, colors, valid, poses, stamps = zip(*out, strict=True)
        return PointCloud(
            points=np.stack(points),
            colors=np.stack(colors),
            valid=np.stack(valid),
            camera_poses=np.stack(poses),
            stamp=float(max(stamps)),
        )

    def _follow(self, plan: Plan, *, watch_force: bool) -> PushReport:
        """Sends ``plan`` and watches it (module docstring, step 3)."""
        lim, drv = self.limits, self.driver
        start = drv.now()
        wall = time.monotonic()
        duration = float(plan.times[-1])
        deadline = safety.Deadline(duration * lim.deadline_factor + lim.deadline_margin_s, start)
        watchdog = safety.Watchdog(lim.watchdog_s)
        watchdog.feed(start)
        force = safety.ForceFilter(lim.force_filter_s)
        tare, peak, last_stamp, force_stamp = None, 0.0, -np.inf, -np.inf
        clock, clock_wall = start, wall  # the driver's clock must keep moving (a frozen simulator)
        joints, times, forces = [], [], []  # forces: the filtered force at each joint reading (0 before tare)
        force_now = 0.0

        def report(status, reason=""):
            return PushReport(
                status=status,
                reason=reason,
                peak_force=peak,
                duration=time.monotonic() - wall,
                trajectory=np.asarray(joints).reshape(-1, self.description.num_joints),
                times=np.asarray(times),
                forces=np.asarray(forces),
            )

        try:
            try:
                self._beat()
                drv.send_trajectory(plan.joints, plan.times)
            except SafetyViolation as e:  # the controller's own limits refused it: nothing moved
                return report(PushStatus.REJECTED, f"controller: {e}")
            while True:
                time.sleep(self.poll_s)
                self._beat()
                if self.cancel.is_set():
                    raise KeyboardInterrupt  # stopped below, before it propagates
                now = drv.now()
                if now > clock:
                    clock, clock_wall = now, time.monotonic()
                elif time.monotonic() - clock_wall > STALL_S:
                    self.stop()
                    return report(PushStatus.COMMS_LOST, f"the arm's clock has not moved for {STALL_S} s")
                if watch_force and now - start >= plan.tare_at:
                    readings, stamps = drv.wrenches(max(force_stamp, start + plan.tare_at))
                    for wrench, t in zip(readings, stamps, strict=True):
                        tare = wrench[:3] if tare is None else tare
                        filtered = force.update(wrench[:3] - tare, t)
                        peak = max(peak, float(filtered))
                        force_stamp = t
                        force_now = float(filtered)
                        if force.exceeded(lim.force_limit):
                            self.stop()
                            self._retreat()
                            why = f"filtered force {filtered:.1f} N > {lim.force_limit} N"
                            return report(PushStatus.FORCE_STOP, why)
                q, stamp = drv.joint_state()
                if stamp > last_stamp:  # one row per joint reading: joints, its time, the force then
                    last_stamp = stamp
                    watchdog.feed(stamp)
                    joints.append(q)
                    times.append(stamp - start)
                    forces.append(force_now)
                why = self._refusal()
                if why:  # refused on the controller's side after it was sent (over ROS: a status)
                    self.stop()
                    return report(PushStatus.REJECTED, f"controller: {why}")
                if not self._linked():
                    self.stop()
                    return report(PushStatus.COMMS_LOST, "the link to the arm dropped")
                if watchdog.expired(now):
                    self.stop()
                    return report(PushStatus.COMMS_LOST, f"no fresh joint state for {lim.watchdog_s} s")
                if drv.protective_stop():
                    return report(PushStatus.PROTECTIVE_STOP, "the arm stopped itself; call recover()")
                if now - start >= duration and np.max(np.abs(q - plan.joints[-1])) <= ARRIVED_RAD:
                    return report(PushStatus.DONE)
                if deadline.passed(now):
                    self.stop()
                    return report(PushStatus.TIMEOUT, f"past the deadline of {deadline.seconds:.2f} s")
        except RobotError as e:  # the driver lost the link or the data went stale mid-motion
            self.stop()
            return report(PushStatus.COMMS_LOST, str(e))
        except BaseException:
            self.stop()  # Ctrl-C or any error mid-motion: the arm holds before anything else
            raise

    def _retreat(self) -> None:
        """Lifts the rod straight up after a force stop (checked like any motion; skipped if refused)."""
        try:
            plan = self.kinematics.lift(self._fresh_joints())
        except RobotError:
            return
        if safety.check_motion(plan, self.limits).ok:
            self._follow(plan, watch_force=False)
