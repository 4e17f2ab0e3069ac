"""``RosDriver``: ``robots.interface.Driver`` over a rosbridge v2 websocket, with roslibpy (the real client).

    driver = RosDriver(RosConfig(port=9090))
    driver.connect()                  # websocket up and a first joint state, else NotConnected
    joints, stamp = driver.joint_state()
    driver.send_trajectory(joints_T7, times_T)          # publishes a JointTrajectory, returns at once
    driver.stop(); driver.recover()                     # std_srvs/Trigger; CommandTimeout if no answer
    points, colors, valid, stamp = driver.cloud(after=driver.now())   # first frame stamped after
    driver.connected                  # False within stale_after of a dropped link (comms_lost)
    driver.close()

Topics and services are those of ``hw.ros.settings.RosConfig`` (served by ``hw.ros.server``, or by a real
``rosbridge_server`` in front of the arm's ROS drivers).

Clock. ``now()`` is this process's ``time.monotonic()``, and every stamp this driver returns is on
that clock. A ROS header stamp (ROS 1 ``secs``/``nsecs`` or ROS 2 ``sec``/``nanosec``) is on the
sender's clock, so it is mapped by a ``hw.ros.stamp_clock.StampClock`` sampled with every
joint-state and wrench message (the least delayed of the last half second; restarted on every
(re)connection and on a jump of more than a second; its module docstring says how). A sender
clock that runs at another rate than real time (a simulator stamping simulated time that lags)
makes stamps look older by up to the drift over half a second; the bridge's default wall stamps
avoid that. ``/robot/protective_stop`` (std_msgs/Bool, no header) is stamped on arrival.

Link. roslibpy reconnects by itself after a dropped connection (back-off from
``reconnect_initial_delay`` to ``reconnect_max_delay``) and then subscribes again (roslibpy waits
one second after the drop before it re-sends subscriptions). ``connected`` is true only while the
websocket is open *and* the last joint state, received on this connection, is younger than
``stale_after``, so a stalled stream reads as lost as well. Commands never queue while the link is
down: ``stop`` and ``recover`` raise ``NotConnected`` then, ``send_trajectory`` also while the
stream is stale (roslibpy itself would send them on reconnection, which for a trajectory could be
much later), and a service call pending when the link drops fails at once.

CBOR. roslibpy 2.1 accepts only ``"none"`` and ``"png"`` subscriptions and drops binary frames;
``hw.ros.roslibpy_shims`` adds ``"cbor"`` (a ``Topic`` subclass and a protocol subclass that
decodes binary frames with ``hw.ros.codec.decode_cbor``). With ``compression = "auto"`` the driver
asks for CBOR when ``cbor2`` imports; a server that ignores the request and answers in JSON works
as well.

Trajectories. With ``trajectory_interface = "topic"`` (default) a trajectory is a
``trajectory_msgs/JointTrajectory`` published on ``trajectory_topic``. With ``"action"`` it is a
``control_msgs/FollowJointTrajectory`` goal for ``trajectory_action``: ROS 1 through the actionlib
topics (``<action>/goal`` and ``/cancel`` advertised, ``/status`` and ``/result`` subscribed), ROS 2
through rosbridge's ``send_action_goal`` / ``cancel_action_goal`` (roslibpy 2.1's protocol calls,
the ones under its ``ActionClient``), by ``hw.ros.goal_client`` (the version chosen once).
roslibpy's own action clients are not used as such: both queue a goal while the link is down
(``send_on_ready``) and the ROS 1 one blocks its constructor for a first status; here a goal,
like a published trajectory, goes out only on a fresh link. The goal's
outcome is ``trajectory_result()`` (``wait_trajectory(timeout)`` blocks for it);
``trajectory_refused()`` says why a goal was rejected (INVALID_JOINTS, INVALID_GOAL, ...), aborted
(PATH_TOLERANCE_VIOLATED, GOAL_TOLERANCE_VIOLATED, ...) or preempted by someone else, which
``hw.executor.Executor`` reports as ``rejected`` with ``controller: <why>``; a goal we cancelled
ourselves (``stop()``) is no refusal: the motion was stopped for the reason the caller already has. An abort
while the arm reports a protective stop is left to that stop (``protective_stop``). ``stop()``
cancels the goal first (best effort), then calls ``stop_service``; with no stop service the cancel
(action) or an empty ``JointTrajectory`` (topic) is the stop, the controllers' own halt.

Camera pose. With ``camera_pose = "tf"`` the driver subscribes to ``tf_topic`` and
``tf_static_topic`` and ``camera_pose(stamp)`` composes ``base_frame -> camera_frame``, every
moving link at its sample nearest the cloud's stamp within ``tf_tolerance`` (``hw.ros.tf``); if the
chain is not there it falls back on ``camera_transform``, and without one it raises ``StaleData``
naming the missing link. With ``"kinematics"`` ``camera_pose`` returns None and
``hw.executor.Executor`` uses the arm's forward kinematics.

Camera. The driver subscribes to the camera topic on the first ``cloud()`` call and unsubscribes
once no ``cloud()`` call has been made for ``cloud_idle`` seconds, so a bridge that renders frames
on demand (``hw.ros.server`` serving the simulator) renders only while someone looks
(``hw.ros.camera_feed``).

Threads: roslibpy's callbacks run on its transport thread (the Twisted reactor by default); they
only parse small messages and store the newest one (the arm's topics in ``hw.ros.arm_feed``).
Clouds are decoded in ``cloud()``, on the caller's thread.
"""

from __future__ import annotations

import collections
import itertools
import logging
import math
import threading
import time

import numpy as np

from hw.ros import roslibpy_shims
from hw.ros.arm_feed import ArmFeed
from hw.ros.camera_feed import CameraFeed
from hw.ros.codec import HAS_CBOR
from hw.ros.dialect import dialect_for
from hw.ros.goal_client import TrajectoryResult, goal_client
from hw.ros.settings import RosConfig
from hw.ros.tf import TfLookupError, pose7_to_matrix
from robots.interface import (
    CameraPoseSource,
    CommandTimeout,
    Driver,
    Heartbeat,
    LinkStatus,
    NotConnected,
    Reconnecting,
    RobotError,
    StaleData,
    TrajectoryRefusal,
)

__all__ = ["RosDriver"]

LOGGER = logging.getLogger(__name__)


class RosDriver(Driver, Heartbeat, LinkStatus, TrajectoryRefusal, CameraPoseSource, Reconnecting):
    """``robots.interface.Driver`` over rosbridge (see the module docstring for the clock and the link),
    with the optional abilities it declares: ``Heartbeat``, ``LinkStatus`` (``connected``),
    ``TrajectoryRefusal``, ``CameraPoseSource`` (``camera_pose``) and ``Reconnecting``.

    Args:
      url: ``ws://host:port`` of the rosbridge server (default: ``config.host`` and ``config.port``).
      config: a ``RosConfig``, or a raw ``[ros]`` table (``hw.config.load_config(path)["ros"]``).
      host, port: override the url's.
    """

    def __init__(
        self,
        url: str | None = None,
        config: RosConfig | dict | None = None,
        *,
        host: str | None = None,
        port: int | None = None,
    ):
        if isinstance(url, RosConfig):  # RosDriver(config)
            url, config = None, url
        if config is None or isinstance(config, dict):
            config = RosConfig.from_table(config or {})
        self.config = config
        self.dialect = dialect_for(config.ros_version)
        url_host, url_port = roslibpy_shims.split_url(url) if url else (config.host, config.port)
        self.host = url_host if host is None else host
        self.port = url_port if port is None else port
        comp = config.compression
        self.compression = ("cbor" if HAS_CBOR else "none") if comp == "auto" else comp
        self._ros = None
        self._topics: list = []
        self._trajectory = None
        self.arm_feed = ArmFeed(config, self._bad)  # joint state, wrench, protective stop, tf
        self._link_up = False
        self._pending: dict[str, tuple[threading.Event, dict]] = {}  # service calls waiting for an answer
        self._ids = itertools.count(1)
        self.statuses: collections.deque = collections.deque(maxlen=100)  # the bridge's status messages
        self._last_trajectory, self._refused = None, ""  # the last trajectory's publish id; its refusal
        self._beats, self._last_beat = 0, -math.inf  # heartbeats sent, and when the last went
        self.goals = goal_client(config, self.dialect, self._bad)  # trajectory (and recovery) goals
        self.bad_messages = 0  # messages that did not fit their type (logged once)
        self._readies = 0
        self.camera_feed = CameraFeed(
            config, subscribe=self._subscribe_cloud, stamp=lambda m, a: self.arm_feed.stamp(m, a, False),
            call_later=self._call_later, connected=lambda: self.connected, on_bad=self._bad,
        )  # fmt: skip

    # ---- Driver

    def connect(self) -> None:
        """Opens the websocket, subscribes, and waits for a first joint state (``connect_timeout``)."""
        if self._ros is not None:
            return
        from roslibpy.core import RosTimeoutError

        c = self.config
        deadline = time.monotonic() + c.connect_timeout
        self.arm_feed.forget()  # nothing of an earlier connection counts
        self.camera_feed.forget()
        factory_cls = roslibpy_shims.factory_class(c.transport, c)
        ros = self._ros = roslibpy_shims.make_ros(self.host, self.port, factory_cls)
        ros.on("ready", lambda proto: self._on_ready(ros, proto))
        ros.on("close", lambda proto: self._on_close(ros, proto))
        ros.on("status", self._on_status)
        ros.connect()
        try:
            ros.run(timeout=c.connect_timeout)
        except RosTimeoutError:
            self.close()
            raise NotConnected(
                f"no rosbridge at ws://{self.host}:{self.port} within {c.connect_timeout} s"
            ) from None
        self._subscribe()
        if not self.arm_feed.wait_joints(deadline):
            self.close()
            url = f"ws://{self.host}:{self.port}"
            raise NotConnected(
                f"rosbridge at {url} sent no {c.joint_states_topic} within {c.connect_timeout} s"
            )

    def _topic(self, name: str, type_: str, **kwargs):
        return roslibpy_shims.topic(self._ros, name, type_, self.compression, **kwargs)

    def _subscribe(self) -> None:
        c = self.config
        subs = [
            (c.joint_states_topic, c.joint_states_type, self.arm_feed.on_joint_state),
            (c.wrench_topic, c.wrench_type, self.arm_feed.on_wrench),
            (c.protective_stop_topic, c.protective_stop_type, self.arm_feed.on_protective_stop),
        ]
        for name, type_, cb in subs:
            t = self._topic(name, type_, queue_length=1)
            t.subscribe(cb)
            self._topics.append(t)
        more = self.goals.subscriptions()  # statuses, results, tf: none may be dropped
        if c.camera_pose == "tf":
            more += [
                (c.tf_topic, c.tf_type, lambda m: self.arm_feed.on_tf(m, False)),
                (c.tf_static_topic, c.tf_type, lambda m: self.arm_feed.on_tf(m, True)),
            ]
        for name, type_, cb in more:
            t = self._topic(name, type_, queue_length=10)
            t.subscribe(cb)
            self._topics.append(t)
        self._trajectory = self._topic(c.trajectory_topic, c.trajectory_type, queue_size=1)
        self._trajectory.advertise()
        ads = [(c.heartbeat_topic, c.heartbeat_type, 1)] if c.heartbeat_topic else []  # as rosbridge wants it
        ads += [(name, type_, 10) for name, type_ in self.goals.advertisements()]
        for name, type_, size in ads:
            t = self._topic(name, type_, queue_size=size)
            t.advertise()
            self._topics.append(t)

    def _subscribe_cloud(self, callback):
        """Subscribes ``callback`` to the camera (None while there is no link)."""
        if self._ros is None:
            return None
        c = self.config
        t = self._topic(c.cloud_topic, c.cloud_type, queue_length=1)
        t.subscribe(callback)
        return t

    def _call_later(self, delay: float, fn) -> None:
        ros = self._ros
        if ros is not None:
            ros.call_later(delay, fn)

    def reconnect(self) -> None:
        """Drops the client and builds a new one: the websocket, every subscription and the
        trajectory's advertisement again, then waits for a first joint state (``NotConnected``
        if none comes within ``connect_timeout``). roslibpy does not always come back by itself
        after a server restart; ``miil live`` calls this while it waits for a dropped link."""
        self.close()
        self.connect()

    def close(self) -> None:
        """Closes the link and stops reconnecting; idempotent."""
        ros, self._ros = self._ros, None
        self._link_up = False
        self._fail_pending()
        if ros is None:
            return
        roslibpy_shims.close_ros(ros)
        self._topics.clear()
        self._trajectory = None
        self.camera_feed.unsubscribed()

    def now(self) -> float:
        """The driver's clock: this process's ``time.monotonic()``, s; every stamp it returns is on it."""
        return time.monotonic()

    @property
    def connected(self) -> bool:
        """The websocket is open and the last joint state is younger than ``stale_after``."""
        ros = self._ros
        if ros is None or not self._link_up or not ros.is_connected:
            return False
        return time.monotonic() - self.arm_feed.joints_arrival < self.config.stale_after

    def joint_state(self) -> tuple[np.ndarray, float]:
        """The newest joint state ``(joints, stamp)``: joints (J,) rad in ``joint_names`` order, stamp
        s on ``now()``'s clock.

        Raises:
          NotConnected: no joint state received since the last ``connect()``.
        """
        return self.arm_feed.joint_state()

    def wrench(self) -> tuple[np.ndarray, float]:
        """The newest flange wrench ``(wrench, stamp)``: wrench (6,) force x, y, z N and torque x, y,
        z N m, stamp s on ``now()``'s clock.

        Raises:
          NotConnected: no wrench received since the last ``connect()``.
        """
        return self.arm_feed.wrench()

    def wrenches(self, after: float) -> tuple[np.ndarray, np.ndarray]:
        """Every wrench reading stamped after ``after`` (of the last 1024): ``(W (N, 6), stamps (N,))``."""
        return self.arm_feed.wrench_history.after(after)

    def protective_stop(self) -> bool:
        """Whether the arm's last ``protective_stop_topic`` message said it stopped itself (False
        before the first one).
        """
        return self.arm_feed.protective_stop

    def heartbeat(self) -> None:
        """The commander's application-level heartbeat (``robots.interface.Heartbeat``): publishes a
        count on ``heartbeat_topic`` from the calling thread, at most every ``command_watchdog / 4``
        s. ``hw.executor.Executor`` calls it from its watch loop, so a planner that hangs stops it
        while the network thread goes on answering pings; ``miil bridge`` then stops the arm within
        ``command_watchdog``. Never raises (a link that is down is the watch loop's to see)."""
        c = self.config
        now = time.monotonic()
        if not c.heartbeat_topic or now - self._last_beat < c.command_watchdog / 4:
            return
        self._last_beat = now
        self._beats += 1
        try:
            self._send({"op": "publish", "topic": c.heartbeat_topic, "msg": {"data": self._beats}})
        except Exception as e:  # noqa: BLE001 (the link is down: nothing to keep alive)
            LOGGER.debug("heartbeat not sent: %s", e)

    def send_trajectory(self, joints: np.ndarray, times: np.ndarray) -> None:
        """Publishes ``joints`` (T, J) rad at ``times`` (T,) s from now as a ``JointTrajectory``
        (header stamp 0: the motion starts on arrival) and returns at once; a refusal by the bridge
        shows later in ``trajectory_refused()``.

        Raises:
          ValueError: shapes other than (T, J) and (T,) with T >= 1, non-finite values, or times
            negative or decreasing.
          NotConnected: the link is down or stale (no joint state for ``stale_after`` s).
        """
        c = self.config
        j = np.asarray(joints, np.float64)
        t = np.asarray(times, np.float64)
        n = len(c.joint_names)
        if j.ndim != 2 or j.shape[1] != n or t.shape != (j.shape[0],) or j.shape[0] == 0:
            raise ValueError(f"joints must be (T, {n}) and times (T,), got {j.shape} and {t.shape}")
        if not (np.all(np.isfinite(j)) and np.all(np.isfinite(t))) or t[0] < 0 or np.any(np.diff(t) < 0):
            raise ValueError("joints and times must be finite, times >= 0 and non-decreasing")
        if c.trajectory_interface == "action":
            self._send_goal(j, t)
            return
        msg = self.dialect.trajectory(j, t, c.joint_names)  # header stamp 0: start on arrival
        pid = f"publish:{c.trajectory_topic}:{next(self._ids)}"
        self._last_trajectory, self._refused = pid, ""
        self._send({"op": "publish", "id": pid, "topic": c.trajectory_topic, "msg": msg})

    def _goal_id(self, action: str) -> str:
        return f"miil:{action}:{id(self)}:{next(self._ids)}:{time.time_ns()}"

    def _send_goal(self, joints: np.ndarray, times: np.ndarray) -> None:
        """The FollowJointTrajectory goal of ``joints`` at ``times`` (``hw.ros.goal_client``).

        Raises:
          NotConnected: the link is down or stale.
        """
        c = self.config
        goal = self.dialect.goal(
            joints, times, c.joint_names, path_tolerance=c.path_tolerance,
            goal_tolerance=c.goal_tolerance, goal_time_tolerance=c.goal_time_tolerance,
        )  # fmt: skip
        track = TrajectoryResult(self._goal_id(c.trajectory_action))
        proto = self._proto(fresh=True)
        self.goals.send(proto, c.trajectory_action, c.trajectory_action_type, goal, track, trajectory=True)
        self._refused, self._last_trajectory = "", None

    @property
    def tf(self):
        """The ``hw.ros.tf.TfBuffer`` of what ``tf_topic`` and ``tf_static_topic`` brought."""
        return self.arm_feed.tf

    @property
    def feedback(self) -> dict | None:
        """The last feedback of the trajectory goal (desired, actual, error), or None."""
        return self.goals.feedback

    def trajectory_result(self) -> TrajectoryResult | None:
        """The last FollowJointTrajectory goal's outcome so far (None before the first goal)."""
        return self.goals.current

    def wait_trajectory(self, timeout: float) -> TrajectoryResult:
        """Waits at most ``timeout`` s for the last goal's result and returns it.

        Raises:
          RobotError: no goal was sent (``trajectory_interface = "topic"``).
          CommandTimeout: no result in time.
        """
        track = self.goals.current
        if track is None:
            raise RobotError("no FollowJointTrajectory goal was sent")
        if not track.event.wait(timeout):
            raise CommandTimeout(
                f"{self.config.trajectory_action}: no result within {timeout} s ({track.state})"
            )
        return track

    def trajectory_refused(self) -> str:
        """Why the controller refused, aborted or (someone else) preempted the last trajectory
        ("" while it runs, once it succeeded, after our own cancel, and while the arm reports a
        protective stop). Topic interface: "" unless the bridge answered its publish with an error
        ``status`` (a plain rosbridge server acknowledges nothing)."""
        track = self.goals.current
        if self.config.trajectory_interface == "action" and track is not None:
            why = track.refusal()
            return "" if why and self.arm_feed.protective_stop else why
        return self._refused

    def stop(self) -> None:
        """Cancels the running goal (action interface; best effort), then ``stop_service``; with
        none, the cancel (action) or an empty ``JointTrajectory`` (topic) is the stop.

        Raises:
          NotConnected: the link is down.
          CommandTimeout: ``stop_service`` did not answer in ``service_timeout``.
        """
        c = self.config
        if c.trajectory_interface == "action":
            self.goals.cancel(lambda: self._proto(fresh=False), c.trajectory_action, self.goals.current)
        if c.stop_service:
            self._trigger(c.stop_service)
            return
        from roslibpy import Message

        proto = self._proto(fresh=False)
        if c.trajectory_interface == "topic":
            msg = self.dialect.trajectory(np.zeros((0, len(c.joint_names))), np.zeros(0), c.joint_names)
            proto.send_ros_message(Message({"op": "publish", "topic": c.trajectory_topic, "msg": msg}))

    def recover(self) -> None:
        """Clears a protective stop: ``recover_action`` (an empty goal, waited on for
        ``recover_timeout``) or ``recover_service``, then each of ``recover_then`` in order.

        Raises:
          NotConnected, CommandTimeout, RobotError: the link is down, no answer in time, refused.
        """
        c = self.config
        if c.recover_action:
            track = TrajectoryResult(self._goal_id(c.recover_action))
            self.goals.send(self._proto(fresh=False), c.recover_action, c.recover_action_type, {}, track,
                            trajectory=False)  # fmt: skip
            if not track.event.wait(c.recover_timeout):
                self.goals.cancel(lambda: self._proto(fresh=False), c.recover_action, track)
                raise CommandTimeout(f"{c.recover_action}: no result within {c.recover_timeout} s")
            if track.state != "SUCCEEDED":
                raise RobotError(
                    f"{c.recover_action} failed: {track.state} {track.text or track.error_string}"
                )
        else:
            self._trigger(c.recover_service)
        for name in c.recover_then:
            self._trigger(name, timeout=c.recover_timeout)

    def cloud(
        self, after: float, timeout: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The first camera frame stamped after ``after`` s (local clock), waiting at most
        ``timeout`` (default ``cloud_timeout``) s: ``(points (N, 3) float32 m in the camera frame,
        colors (N, 3) in [0, 1] (zeros without an rgb field), valid (N,) bool, stamp s)``.

        Raises:
          StaleData: no such frame in time, or one that does not decode as ``PointCloud2``.
        """
        return self.camera_feed.cloud(after, self.config.cloud_timeout if timeout is None else timeout)

    def camera_pose(self, stamp: float | None = None) -> np.ndarray | None:
        """(4, 4) camera-to-base transform of a cloud stamped ``stamp`` (local clock; None: the
        newest), from /tf (module docstring), else ``camera_transform``; None with
        ``camera_pose = "kinematics"`` (the arm's kinematics decide).

        Raises:
          StaleData: neither the tf chain (the message names the missing or stale link) nor a
            configured ``camera_transform``.
        """
        c = self.config
        if c.camera_pose == "kinematics":
            return None
        try:
            return self.arm_feed.tf.lookup(c.base_frame, c.camera_frame, stamp, c.tf_tolerance)
        except TfLookupError as e:
            if c.camera_transform:
                LOGGER.debug("camera pose from [ros] camera_transform: %s", e)
                return pose7_to_matrix(c.camera_transform)
            raise StaleData(
                f"no camera pose for the cloud: {e}; and no [ros] camera_transform to fall back on"
            ) from None

    # ---- sending

    def _proto(self, fresh: bool):
        """The open link's protocol; ``NotConnected`` if it is down (or, with ``fresh``, stale)."""
        ros = self._ros
        proto = roslibpy_shims.protocol_of(ros)
        up = proto is not None and self._link_up and ros.is_connected
        if not up or (fresh and not self.connected):
            state = "down" if not up else f"stale (no joint state for {self.config.stale_after} s)"
            raise NotConnected(f"rosbridge link to ws://{self.host}:{self.port} is {state}")
        return proto

    def _send(self, message: dict) -> None:
        from roslibpy import Message

        self._proto(fresh=True).send_ros_message(Message(message))

    def _trigger(self, service: str, timeout: float | None = None) -> None:
        from roslibpy import Message

        timeout = self.config.service_timeout if timeout is None else timeout
        proto = self._proto(fresh=False)  # stop and recover go out whenever the link is open
        rid = f"call_service:{service}:{next(self._ids)}"
        done, box = threading.Event(), {}

        def ok(response):
            box["values"] = dict(response)
            done.set()

        def failed(error):
            box["error"] = error
            done.set()

        self._pending[rid] = (done, box)
        msg = {
            "op": "call_service",
            "id": rid,
            "service": service,
            "type": self.config.service_type,
            "args": {},
        }
        try:
            proto.send_ros_service_request(Message(msg), ok, failed)
            answered = done.wait(timeout)
        finally:
            self._pending.pop(rid, None)
            getattr(proto, "_pending_service_requests", {}).pop(rid, None)
        if not answered:
            raise CommandTimeout(f"{service}: no answer within {timeout} s")
        if "lost" in box:
            raise NotConnected(f"{service}: the link dropped before the answer")
        if "error" in box:
            raise RobotError(f"{service} failed: {box['error']}")
        values = box["values"]
        if not values.get("success", False):
            raise RobotError(f"{service} refused: {values.get('message', '')}")

    def _fail_pending(self) -> None:
        for done, box in list(self._pending.values()):
            box["lost"] = True
            done.set()

    @property
    def reconnects(self) -> int:
        """How many times the link came back after the first connection."""
        return max(0, self._readies - 1)

    # ---- callbacks (roslibpy's thread)

    def _on_ready(self, ros, proto) -> None:
        if ros is not self._ros:  # a link of a closed connection came up after all: end it
            try:
                proto.send_close()
            except Exception:
                pass
            return
        self.arm_feed.new_link()  # fresh means: received on this connection
        self._link_up = True
        self._readies += 1
        LOGGER.info("rosbridge link to ws://%s:%s is up", self.host, self.port)

    def _on_close(self, ros, _proto) -> None:
        if ros is not self._ros:
            return
        self._link_up = False
        self.arm_feed.new_link()
        self._fail_pending()
        LOGGER.info("rosbridge link to ws://%s:%s dropped", self.host, self.port)

    def _on_status(self, message: dict) -> None:
        self.statuses.append(message)
        if message.get("level") == "error" and message.get("id") == self._last_trajectory:
            self._refused = str(message.get("msg", "refused"))
        log = LOGGER.warning if message.get("level") in ("error", "warning") else LOGGER.debug
        log("rosbridge status (%s): %s", message.get("level"), message.get("msg"))

    def _bad(self, what: str, e: Exception) -> None:
        self.bad_messages += 1
        if self.bad_messages == 1:
            LOGGER.warning(
                "dropped a %s message that does not fit its type: %s (further ones are counted)", what, e
            )

    def __repr__(self) -> str:
        return f"RosDriver(ws://{self.host}:{self.port}, connected={self.connected})"
