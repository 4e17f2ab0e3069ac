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
sender's clock (wall time for ``hw.ros.server``'s default and for ROS drivers, possibly of another
machine; simulated time with the bridge's ``stamp_clock = "driver"``), so it is mapped:
``local = stamp + offset``, where ``offset`` is the smallest ``arrival - stamp`` of the joint-state
and wrench messages of the last half second (the least delayed message: a mapped stamp is late by
that message's transport delay, never early, and never later than its own arrival). The estimate
restarts on every (re)connection and when ``arrival - stamp`` jumps up by more than a second (a
restarted simulator, a wall clock set back). A sender clock that runs at another rate than real
time (a simulator stamping simulated time that lags) makes stamps look older by up to the drift
over half a second; the bridge's default wall stamps avoid that. A stamp of zero means "unset" and
maps to the arrival time. ``/robot/protective_stop`` (std_msgs/Bool, no header) is stamped on arrival.

Link. roslibpy reconnects by itself after a dropped connection (back-off from
``reconnect_initial_delay`` to ``reconnect_max_delay``) and then subscribes again (roslibpy waits
one second after the drop before it re-sends subscriptions). ``connected`` is true only while the
websocket is open *and* the last joint state, received on this connection, is younger than
``stale_after``, so a stalled stream reads as lost as well. Commands never queue while the link is
down: ``stop`` and ``recover`` raise ``NotConnected`` then, ``send_trajectory`` also while the
stream is stale (roslibpy itself would send them on reconnection, which for a trajectory could be
much later), and a service call pending when the link drops fails at once.

CBOR. roslibpy 2.1 accepts only ``"none"`` and ``"png"`` subscriptions and drops binary frames; this
module adds ``"cbor"`` (a ``Topic`` subclass and a protocol subclass that decodes binary frames with
``hw.ros.codec.decode_cbor``). With ``compression = "auto"`` it asks for CBOR when ``cbor2`` imports; a
server that ignores the request and answers in JSON works as well.

Trajectories. With ``trajectory_interface = "topic"`` (default) a trajectory is a
``trajectory_msgs/JointTrajectory`` published on ``trajectory_topic``. With ``"action"`` it is a
``control_msgs/FollowJointTrajectory`` goal for ``trajectory_action``: ROS 1 through the actionlib
topics (``<action>/goal`` and ``/cancel`` advertised, ``/status`` and ``/result`` subscribed), ROS 2
through rosbridge's ``send_action_goal`` / ``cancel_action_goal`` (roslibpy 2.1's protocol calls,
the ones under its ``ActionClient``). roslibpy's own action clients are not used as such: both queue
a goal while the link is down (``send_on_ready``) and the ROS 1 one blocks its constructor for a
first status; here a goal, like a published trajectory, goes out only on a fresh link. The goal's
outcome is ``trajectory_result()`` (``wait_trajectory(timeout)`` blocks for it);
``trajectory_refused()`` says why a goal was rejected (INVALID_JOINTS, INVALID_GOAL, ...), aborted
(PATH_TOLERANCE_VIOLATED, GOAL_TOLERANCE_VIOLATED, ...) or preempted by someone else, which
``hw.executor.Executor`` reports as ``rejected`` with ``controller: <why>``; a goal we cancelled ourselves
(``stop()``) is no refusal: the motion was stopped for the reason the caller already has. An abort
while the arm reports a protective stop is left to that stop (``protective_stop``). ``stop()``
cancels the goal first (best effort), then calls ``stop_service``; with no stop service the cancel
(action) or an empty ``JointTrajectory`` (topic) is the stop, the controllers' own halt.

Camera pose. With ``camera_pose = "tf"`` the driver subscribes to ``tf_topic`` and
``tf_static_topic`` and ``camera_pose(stamp)`` composes ``base_frame -> camera_frame``, every
moving link at its sample nearest the cloud's stamp within ``tf_tolerance`` (``hw.ros.tf``); if the
chain is not there it falls back on ``camera_transform``, and without one it raises ``StaleData``
naming the missing link. With ``"kinematics"`` ``camera_pose`` returns None and ``hw.executor.Executor`` uses
the arm's forward kinematics.

Camera. The driver subscribes to the camera topic on the first ``cloud()`` call and unsubscribes
once no ``cloud()`` call has been made for ``cloud_idle`` seconds, so a bridge that renders frames
on demand (``hw.ros.server`` serving the simulator) renders only while someone looks.

Threads: roslibpy's callbacks run on its transport thread (the Twisted reactor by default); they
only parse small messages and store the newest one. Clouds are decoded in ``cloud()``, on the
caller's thread.
"""

from __future__ import annotations

import collections
import itertools
import logging
import math
import threading
import time
import urllib.parse

import numpy as np

from hw.ros import pointcloud2
from hw.ros.codec import HAS_CBOR, decode_cbor, error_name, goal_message, trajectory_message
from hw.ros.settings import RosConfig
from hw.ros.tf import TfBuffer, TfLookupError, pose7_to_matrix, transform_to_matrix
from robots.interface import CommandTimeout, NotConnected, RobotError, StaleData
from robots.wrench import WrenchHistory

__all__ = ["RosDriver", "StampClock", "TrajectoryResult"]

LOGGER = logging.getLogger(__name__)

_ROS1_STATUS = {0: "PENDING", 1: "ACTIVE", 2: "PREEMPTED", 3: "SUCCEEDED", 4: "ABORTED", 5: "REJECTED",
                6: "PREEMPTING", 7: "RECALLING", 8: "RECALLED", 9: "LOST"}  # fmt: skip
_ROS2_STATUS = {0: "PENDING", 1: "PENDING", 2: "ACTIVE", 3: "PREEMPTING", 4: "SUCCEEDED", 5: "PREEMPTED",
                6: "ABORTED"}  # fmt: skip
_TERMINAL = ("PREEMPTED", "SUCCEEDED", "ABORTED", "REJECTED", "RECALLED", "LOST")


class TrajectoryResult:
    """The outcome of the last FollowJointTrajectory goal: ``state`` (PENDING, ACTIVE, SUCCEEDED,
    ABORTED, REJECTED, PREEMPTED, RECALLED, LOST), ``error_code`` and ``error_string`` of the result,
    ``canceled`` (we cancelled it) and ``done`` (a terminal state)."""

    def __init__(self, goal_id: str):
        self.goal_id = goal_id
        self.state = "PENDING"
        self.error_code = 0
        self.error_string = ""
        self.text = ""  # the status text
        self.canceled = False
        self.event = threading.Event()

    @property
    def done(self) -> bool:
        """The goal reached a terminal state (SUCCEEDED, ABORTED, REJECTED, PREEMPTED, RECALLED, LOST)."""
        return self.state in _TERMINAL

    def finish(self, state: str, error_code: int = 0, error_string: str = "", text: str = "") -> None:
        """Records the goal's terminal ``state`` and result (once: later calls are ignored) and wakes
        whoever waits on ``event``; a SUCCEEDED with a non-zero ``error_code`` counts as ABORTED."""
        if self.done:
            return
        if state == "SUCCEEDED" and error_code != 0:  # a controller that says so in the code only
            state = "ABORTED"
        self.state, self.error_code, self.error_string = state, int(error_code), error_string
        self.text = text or self.text
        self.event.set()

    def refusal(self) -> str:
        """Why the controller did not carry the goal out, in words ("" if it did, if it runs, or if
        we cancelled it)."""
        why = self.error_string or self.text
        detail = f"{error_name(self.error_code)}: {why}" if self.error_code else why
        if self.state == "REJECTED":
            return f"goal rejected: {detail}".rstrip(": ")
        if self.state == "ABORTED":
            return f"goal aborted: {detail}".rstrip(": ")
        if self.state in ("PREEMPTED", "RECALLED") and not self.canceled:
            return f"goal preempted (not by this client): {detail}".rstrip(": ")
        if self.state == "LOST":
            return "goal lost: the controller does not know it"
        return ""

    def __repr__(self) -> str:
        return f"TrajectoryResult({self.goal_id}, {self.state}, {self.error_code}, {self.error_string!r})"


def _field_path(msg: dict, path: str):
    for key in path.split("."):
        msg = msg[key]
    return msg


class StampClock:
    """Maps a sender's stamps to ``time.monotonic()``: the least-delayed message of a sliding window."""

    def __init__(self, window: float = 0.5, jump: float = 1.0):
        self.window, self.jump = window, jump
        self._samples: collections.deque = collections.deque()  # (arrival, offset), offsets increasing
        self._lock = threading.Lock()

    def reset(self) -> None:
        """Forgets every observation (a new connection: the sender's clock may differ)."""
        with self._lock:
            self._samples.clear()

    def observe(self, stamp: float, arrival: float) -> None:
        """Takes one message stamped ``stamp`` (the sender's clock, s) that arrived at ``arrival``
        (``time.monotonic()``, s) into the offset estimate. A stamp <= 0 (unset) is ignored; an offset
        more than ``jump`` s above the best one of the window restarts the estimate.
        """
        if stamp <= 0.0:
            return
        o = arrival - stamp
        with self._lock:
            s = self._samples
            if s and o - s[0][1] > self.jump:  # the sender's clock jumped back (or a very late message)
                s.clear()
            while s and s[-1][1] >= o:
                s.pop()
            s.append((arrival, o))
            while s[0][0] < arrival - self.window and len(s) > 1:
                s.popleft()

    def to_local(self, stamp: float, arrival: float) -> float:
        """``stamp`` on the local clock (``arrival`` if unset or nothing observed yet)."""
        if stamp <= 0.0:
            return arrival
        with self._lock:
            if not self._samples:
                return arrival
            return min(stamp + self._samples[0][1], arrival)  # never later than it arrived


def _transport_classes(transport: str, config: RosConfig):
    """roslibpy's factory for ``transport``, subclassed for CBOR frames, status messages and back-off."""
    from roslibpy import Message
    from roslibpy.comm import select_factory

    base = select_factory(None if transport == "default" else transport)

    class Protocol(base.protocol):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self._message_handlers["status"] = self._handle_status
            self._message_handlers["service_response"] = self._handle_service_response_quietly

        def _handle_status(self, message):
            self.factory.emit("status", dict(message))

        def _handle_service_response_quietly(self, message):
            if message.get("id") in self._pending_service_requests:
                self._handle_service_response(message)
            else:  # answered after we gave up on it
                LOGGER.debug("late service response %s", message.get("id"))

        def onMessage(self, payload, isBinary):
            if not isBinary:
                return super().onMessage(payload, isBinary)
            try:
                message = Message(decode_cbor(payload))
                handler = self._message_handlers.get(message.get("op"))
                if handler is not None:
                    handler(message)
            except Exception:
                LOGGER.exception("could not handle a binary (CBOR) rosbridge message")

    attrs = {
        "protocol": Protocol,
        "initialDelay": config.reconnect_initial_delay,
        "delay": config.reconnect_initial_delay,
        "maxDelay": config.reconnect_max_delay,
        "factor": 2.0,
    }
    return type("MiilRosBridgeClientFactory", (base,), attrs)


def _split_url(url: str) -> tuple[str, int]:
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "ws" or not parts.hostname:
        raise ValueError(f"rosbridge url must be ws://host[:port], got {url!r}")
    return parts.hostname, parts.port or 9090


def _make_ros(host: str, port: int, factory_cls):
    """A ``roslibpy.Ros`` on ``factory_cls``, not connected yet (``Ros.__init__`` of roslibpy 2.1 with
    our factory, less its ``connect()``: listeners must be in place before the link can come up)."""
    import roslibpy

    class Ros(roslibpy.Ros):
        def __init__(self):
            self._id_counter = 0
            self.factory = factory_cls(factory_cls.create_url(host, port, False))
            self.is_connecting = False

    return Ros()


def _stop_reconnecting(factory) -> None:
    if hasattr(factory, "stopTrying"):  # twisted's ReconnectingClientFactory
        from twisted.internet import reactor

        reactor.callFromThread(factory.stopTrying)
    else:  # roslibpy's asyncio factory
        factory._stop = True


class RosDriver:
    """``robots.interface.Driver`` over rosbridge (see the module docstring for the clock and the link).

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
        url_host, url_port = _split_url(url) if url else (config.host, config.port)
        self.host = url_host if host is None else host
        self.port = url_port if port is None else port
        comp = config.compression
        self.compression = ("cbor" if HAS_CBOR else "none") if comp == "auto" else comp
        self._ros = None
        self._topics: list = []
        self._trajectory = None
        self._clock = StampClock()
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._joints: tuple[np.ndarray, float] | None = None
        self._joints_arrival = -math.inf
        self._wrench: tuple[np.ndarray, float] | None = None
        self._wrench_history = WrenchHistory()  # every reading, for wrenches(after) (the force filter)
        self._pstop = False
        self._cloud: tuple[dict, float] | None = None  # raw message, local stamp
        self._decoded: tuple[dict, tuple] | None = None  # (raw message, its decoded arrays)
        self._link_up = False
        self._pending: dict[str, tuple[threading.Event, dict]] = {}  # service calls waiting for an answer
        self._ids = itertools.count(1)
        self.statuses: collections.deque = collections.deque(maxlen=100)  # the bridge's status messages
        self._last_trajectory, self._refused = None, ""  # the last trajectory's publish id; its refusal
        self._beats, self._last_beat = 0, -math.inf  # heartbeats sent, and when the last went
        self._goal: TrajectoryResult | None = None  # the last FollowJointTrajectory goal
        self._recover_goal: TrajectoryResult | None = None
        self.feedback: dict | None = None  # the last goal feedback (desired, actual, error)
        self.tf = TfBuffer()
        self._ros1_goals: dict[str, TrajectoryResult] = {}  # ROS 1 goal id -> its outcome
        self.bad_messages = 0  # messages that did not fit their type (logged once)
        self._readies = 0
        self._sub_lock = threading.Lock()
        self._cloud_topic = None  # subscribed while clouds are wanted
        self._cloud_waiters = 0
        self._cloud_wanted = -math.inf

    # ---- Driver

    def connect(self) -> None:
        """Opens the websocket, subscribes, and waits for a first joint state (``connect_timeout``)."""
        if self._ros is not None:
            return
        from roslibpy.core import RosTimeoutError

        c = self.config
        deadline = time.monotonic() + c.connect_timeout
        with self._lock:  # nothing of an earlier connection counts
            self._joints = self._wrench = self._cloud = self._decoded = None
            self._joints_arrival = -math.inf
        factory_cls = _transport_classes(c.transport, c)
        ros = self._ros = _make_ros(self.host, self.port, factory_cls)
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
        with self._lock:
            while self._joints is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._changed.wait(min(left, 0.05))
            got = self._joints is not None
        if not got:
            self.close()
            url = f"ws://{self.host}:{self.port}"
            raise NotConnected(
                f"rosbridge at {url} sent no {c.joint_states_topic} within {c.connect_timeout} s"
            )

    def _topic(self, name: str, type_: str, **kwargs):
        import roslibpy

        class Topic(roslibpy.Topic):  # roslibpy 2.1 refuses "cbor" itself
            SUPPORTED_COMPRESSION_TYPES = ("png", "none", "cbor")

        return Topic(self._ros, name, type_, compression=self.compression, **kwargs)

    def _subscribe(self) -> None:
        c = self.config
        subs = [
            (c.joint_states_topic, c.joint_states_type, self._on_joint_state),
            (c.wrench_topic, c.wrench_type, self._on_wrench),
            (c.protective_stop_topic, c.protective_stop_type, self._on_protective_stop),
        ]
        for name, type_, cb in subs:
            t = self._topic(name, type_, queue_length=1)
            t.subscribe(cb)
            self._topics.append(t)
        more = []  # statuses, results, tf: none may be dropped
        if c.camera_pose == "tf":
            more += [
                (c.tf_topic, c.tf_type, lambda m: self._on_tf(m, False)),
                (c.tf_static_topic, c.tf_type, lambda m: self._on_tf(m, True)),
            ]
        if c.ros_version == 1:
            for action, type_, which in self._ros1_actions():
                more += [
                    (f"{action}/status", "actionlib_msgs/GoalStatusArray", self._on_status_list),
                    (f"{action}/result", f"{type_}ActionResult", self._on_result),
                ]
                if which == "trajectory":
                    more.append((f"{action}/feedback", f"{type_}ActionFeedback", self._on_feedback))
        for name, type_, cb in more:
            t = self._topic(name, type_, queue_length=10)
            t.subscribe(cb)
            self._topics.append(t)
        self._trajectory = self._topic(c.trajectory_topic, c.trajectory_type, queue_size=1)
        self._trajectory.advertise()
        if c.heartbeat_topic:  # advertised as a rosbridge_server wants it; published by heartbeat()
            beat = self._topic(c.heartbeat_topic, c.heartbeat_type, queue_size=1)
            beat.advertise()
            self._topics.append(beat)
        if c.ros_version == 1:
            for action, type_, _ in self._ros1_actions():
                for name, ttype in (
                    (f"{action}/goal", f"{type_}ActionGoal"),
                    (f"{action}/cancel", "actionlib_msgs/GoalID"),
                ):
                    t = self._topic(name, ttype, queue_size=10)
                    t.advertise()
                    self._topics.append(t)

    def _ros1_actions(self) -> list[tuple[str, str, str]]:
        """(action, type, which) of the ROS 1 actions this driver uses."""
        c = self.config
        out = []
        if c.trajectory_interface == "action":
            out.append((c.trajectory_action, c.trajectory_action_type, "trajectory"))
        if c.recover_action:
            out.append((c.recover_action, c.recover_action_type, "recover"))
        return out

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
        try:
            _stop_reconnecting(ros.factory)
            ros.close(timeout=1.0)
        except Exception as e:  # closing an already dead link
            LOGGER.debug("rosbridge close: %s", e)
        observer = getattr(getattr(ros.factory, "_manager", None), "_log_observer", None)
        if observer is not None:  # roslibpy starts one Twisted log observer per connection
            try:
                observer.stop()
            except Exception:
                pass
        self._topics.clear()
        self._trajectory = None
        with self._sub_lock:
            self._cloud_topic = None

    def now(self) -> float:
        """The driver's clock: this process's ``time.monotonic()``, s; every stamp it returns is on it."""
        return time.monotonic()

    @property
    def connected(self) -> bool:
        """The websocket is open and the last joint state is younger than ``stale_after``."""
        ros = self._ros
        if ros is None or not self._link_up or not ros.is_connected:
            return False
        return time.monotonic() - self._joints_arrival < self.config.stale_after

    def joint_state(self) -> tuple[np.ndarray, float]:
        """The newest joint state ``(joints, stamp)``: joints (J,) rad in ``joint_names`` order, stamp
        s on ``now()``'s clock.

        Raises:
          NotConnected: no joint state received since the last ``connect()``.
        """
        with self._lock:
            got = self._joints
        if got is None:
            raise NotConnected("no joint state received yet")
        return got[0].copy(), got[1]

    def wrench(self) -> tuple[np.ndarray, float]:
        """The newest flange wrench ``(wrench, stamp)``: wrench (6,) force x, y, z N and torque x, y,
        z N m, stamp s on ``now()``'s clock.

        Raises:
          NotConnected: no wrench received since the last ``connect()``.
        """
        with self._lock:
            got = self._wrench
        if got is None:
            raise NotConnected("no wrench received yet")
        return got[0].copy(), got[1]

    def wrenches(self, after: float) -> tuple[np.ndarray, np.ndarray]:
        """Every wrench reading stamped after ``after`` (of the last 1024): ``(W (N, 6), stamps (N,))``."""
        return self._wrench_history.after(after)

    def protective_stop(self) -> bool:
        """Whether the arm's last ``protective_stop_topic`` message said it stopped itself (False
        before the first one).
        """
        return self._pstop

    def heartbeat(self) -> None:
        """The commander's application-level heartbeat (``robots.interface.Heartbeat``): publishes a
        count on ``heartbeat_topic`` from the calling thread, at most every ``command_watchdog / 4``
        s. ``hw.executor.Executor`` calls it from its watch loop, so a planner that hangs stops it while the
        network thread goes on answering pings; ``miil bridge`` then stops the arm within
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
        msg = trajectory_message(j, t, c.joint_names, c.ros_version)  # header stamp 0: start on arrival
        pid = f"publish:{c.trajectory_topic}:{next(self._ids)}"
        self._last_trajectory, self._refused = pid, ""
        self._send({"op": "publish", "id": pid, "topic": c.trajectory_topic, "msg": msg})

    def _goal_id(self, action: str) -> str:
        return f"miil:{action}:{id(self)}:{next(self._ids)}:{time.time_ns()}"

    def _send_goal(self, joints: np.ndarray, times: np.ndarray) -> None:
        """The FollowJointTrajectory goal of ``joints`` at ``times`` (ROS 1 topic or ROS 2 op)."""
        c = self.config
        goal = goal_message(
            joints, times, c.joint_names, c.ros_version, path_tolerance=c.path_tolerance,
            goal_tolerance=c.goal_tolerance, goal_time_tolerance=c.goal_time_tolerance,
        )  # fmt: skip
        gid = self._goal_id(c.trajectory_action)
        track = TrajectoryResult(gid)
        self._send_action(
            action=c.trajectory_action,
            type_=c.trajectory_action_type,
            goal=goal,
            track=track,
            feedback=self._on_feedback_values,
        )
        self._goal, self._refused, self._last_trajectory = track, "", None

    def _send_action(self, action: str, type_: str, goal: dict, track: TrajectoryResult, feedback=None,
                     fresh: bool = True) -> None:  # fmt: skip
        """Sends ``goal`` to ``action`` with ``track``'s id; its outcome lands in ``track``.

        Raises:
          NotConnected: the link is down (or, with ``fresh``, stale).
        """
        from roslibpy import Message

        c = self.config
        proto = self._proto(fresh=fresh)
        if c.ros_version == 1:
            body = {
                "header": pointcloud2.make_header("", 0.0, 1),
                "goal_id": {"stamp": pointcloud2.stamp_from_seconds(0.0, 1), "id": track.goal_id},
                "goal": goal,
            }
            self._ros1_goals[track.goal_id] = track
            proto.send_ros_message(Message({"op": "publish", "topic": f"{action}/goal", "msg": body}))
            return
        pkg, _, name = type_.rpartition("/")
        msg = Message({
            "op": "send_action_goal", "id": track.goal_id, "action": action,
            "action_type": type_ if "/action/" in type_ else f"{pkg}/action/{name}",
            "args": goal, "feedback": feedback is not None,
        })  # fmt: skip

        def done(result):
            values = result.get("values") if hasattr(result, "get") else None
            values = values if isinstance(values, dict) else {"error_string": str(values or "")}
            status = result.get("status")
            code = getattr(status, "value", status)
            state = _ROS2_STATUS.get(code, "ABORTED") if not isinstance(code, str) else "ABORTED"
            track.finish(state, values.get("error_code", 0) or 0, str(values.get("error_string", "")))

        def failed(result):
            values = result.get("values") if isinstance(result, dict) else result
            values = values if isinstance(values, dict) else {"error_string": str(values or "")}
            track.finish("REJECTED", values.get("error_code", 0) or 0, str(values.get("error_string", "")))

        track.state = "ACTIVE"
        proto.send_ros_action_goal(msg, done, feedback or (lambda _values: None), failed)

    def _cancel_goal(self, action: str, track: TrajectoryResult | None) -> None:
        """Cancels ``track``'s goal if it still runs (best effort: never raises)."""
        from roslibpy import Message

        if track is None or track.done:
            return
        track.canceled = True
        try:
            proto = self._proto(fresh=False)
            if self.config.ros_version == 1:
                body = {"stamp": pointcloud2.stamp_from_seconds(0.0, 1), "id": track.goal_id}
                proto.send_ros_message(Message({"op": "publish", "topic": f"{action}/cancel", "msg": body}))
            else:
                proto.send_ros_message(
                    Message({"op": "cancel_action_goal", "id": track.goal_id, "action": action})
                )
        except Exception as e:  # noqa: BLE001 (the stop itself follows)
            LOGGER.warning("could not cancel goal %s: %s", track.goal_id, e)

    def trajectory_result(self) -> TrajectoryResult | None:
        """The last FollowJointTrajectory goal's outcome so far (None before the first goal)."""
        return self._goal

    def wait_trajectory(self, timeout: float) -> TrajectoryResult:
        """Waits at most ``timeout`` s for the last goal's result and returns it.

        Raises:
          RobotError: no goal was sent (``trajectory_interface = "topic"``).
          CommandTimeout: no result in time.
        """
        track = self._goal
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
        track = self._goal
        if self.config.trajectory_interface == "action" and track is not None:
            why = track.refusal()
            return "" if why and self._pstop else why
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
            self._cancel_goal(c.trajectory_action, self._goal)
        if c.stop_service:
            self._trigger(c.stop_service)
            return
        from roslibpy import Message

        proto = self._proto(fresh=False)
        if c.trajectory_interface == "topic":
            msg = trajectory_message(
                np.zeros((0, len(c.joint_names))), np.zeros(0), c.joint_names, c.ros_version
            )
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
            self._recover_goal = track
            self._send_action(c.recover_action, c.recover_action_type, {}, track, fresh=False)
            if not track.event.wait(c.recover_timeout):
                self._cancel_goal(c.recover_action, track)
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
        timeout = self.config.cloud_timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        self._want_clouds(+1)
        try:
            return self._wait_cloud(after, timeout, deadline)
        finally:
            self._want_clouds(-1)
            ros = self._ros
            if ros is not None:  # check for idleness once cloud_idle has passed
                ros.call_later(self.config.cloud_idle + 0.05, self._drop_cloud_subscription_if_idle)

    def _want_clouds(self, delta: int) -> None:
        """Subscribes to the camera on the first ``cloud()`` call (see ``cloud_idle``)."""
        with self._sub_lock:
            self._cloud_waiters += delta
            self._cloud_wanted = time.monotonic()
            if delta > 0 and self._cloud_topic is None and self._ros is not None:
                c = self.config
                self._cloud_topic = self._topic(c.cloud_topic, c.cloud_type, queue_length=1)
                self._cloud_topic.subscribe(self._on_cloud)

    def _drop_cloud_subscription_if_idle(self) -> None:
        with self._sub_lock:
            idle = time.monotonic() - self._cloud_wanted > self.config.cloud_idle
            if self._cloud_waiters > 0 or not idle or self._cloud_topic is None:
                return
            topic, self._cloud_topic = self._cloud_topic, None
            topic.unsubscribe()  # under the lock: it drops every listener of the topic's name

    def _wait_cloud(self, after: float, timeout: float, deadline: float):
        with self._lock:
            while self._cloud is None or not self._cloud[1] > after:
                left = deadline - time.monotonic()
                if left <= 0:
                    state = "connected" if self.connected else "not connected"
                    raise StaleData(
                        f"no {self.config.cloud_topic} frame stamped after {after:.3f} "
                        f"within {timeout} s ({state})"
                    )
                self._changed.wait(left)
            raw, stamp = self._cloud
            cached = self._decoded
        if cached is not None and cached[0] is raw:
            return cached[1]
        try:
            c = pointcloud2.decode(raw)
        except ValueError as e:
            raise StaleData(f"{self.config.cloud_topic}: undecodable PointCloud2: {e}") from e
        colors = c.colors if c.colors is not None else np.zeros_like(c.points)
        out = (c.points, colors, c.valid, stamp)
        with self._lock:
            if self._cloud is not None and self._cloud[0] is raw:
                self._decoded = (raw, out)
        return out

    # ---- sending

    def _proto(self, fresh: bool):
        """The open link's protocol; ``NotConnected`` if it is down (or, with ``fresh``, stale)."""
        ros = self._ros
        proto = getattr(ros.factory, "_proto", None) if ros is not None else None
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
        msg = Message(
            {
                "op": "call_service",
                "id": rid,
                "service": service,
                "type": self.config.service_type,
                "args": {},
            }
        )
        try:
            proto.send_ros_service_request(msg, ok, failed)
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
        self._clock.reset()
        self._joints_arrival = -math.inf  # fresh means: received on this connection
        self._link_up = True
        self._readies += 1
        LOGGER.info("rosbridge link to ws://%s:%s is up", self.host, self.port)

    def _on_close(self, ros, _proto) -> None:
        if ros is not self._ros:
            return
        self._link_up = False
        self._joints_arrival = -math.inf
        self._clock.reset()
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

    def _stamp(self, msg: dict, arrival: float, observe: bool) -> float:
        stamp = pointcloud2.stamp_to_seconds(msg["header"]["stamp"])
        if observe:
            self._clock.observe(stamp, arrival)
        return self._clock.to_local(stamp, arrival)

    def _on_joint_state(self, msg: dict) -> None:
        arrival = time.monotonic()
        try:
            names = list(self.config.joint_names)
            got = msg.get("name") or names
            pos = np.asarray(msg["position"], np.float64)
            if pos.shape != (len(got),) or sorted(got) != sorted(names):
                raise ValueError(f"joints {got} with {pos.shape[0] if pos.ndim else 0} positions")
            joints = pos[[got.index(n) for n in names]] if got != names else pos
            stamp = self._stamp(msg, arrival, observe=True)
        except (KeyError, TypeError, ValueError) as e:
            self._bad("joint state", e)
            return
        with self._lock:
            self._joints = (joints, stamp)
            self._joints_arrival = arrival
            self._changed.notify_all()

    def _on_wrench(self, msg: dict) -> None:
        arrival = time.monotonic()
        try:
            f, tq = msg["wrench"]["force"], msg["wrench"]["torque"]
            w = np.array([f["x"], f["y"], f["z"], tq["x"], tq["y"], tq["z"]], np.float64)
            stamp = self._stamp(msg, arrival, observe=True)
        except (KeyError, TypeError, ValueError) as e:
            self._bad("wrench", e)
            return
        with self._lock:
            self._wrench = (w, stamp)
            self._wrench_history.append(w, stamp)

    def _on_protective_stop(self, msg: dict) -> None:
        c = self.config
        try:
            data = _field_path(msg, c.protective_stop_field)
        except (KeyError, TypeError):
            data = None
        if c.protective_stop_ok:  # an integer mode: anything but the ok values is a stop
            if not isinstance(data, int) or isinstance(data, bool):
                self._bad("protective stop", ValueError(f"{c.protective_stop_field} {data!r}"))
                return
            self._pstop = data not in c.protective_stop_ok
            return
        if not isinstance(data, bool):
            self._bad("protective stop", ValueError(f"{c.protective_stop_field} {data!r}"))
            return
        self._pstop = data

    def _on_status_list(self, msg: dict) -> None:
        try:
            for st in msg["status_list"]:
                track = self._ros1_goals.get(st["goal_id"]["id"])
                if track is None or track.done:
                    continue
                state = _ROS1_STATUS.get(int(st["status"]), "LOST")
                track.text = str(st.get("text", ""))
                if state not in _TERMINAL:  # a terminal state comes with its result on <action>/result
                    track.state = state
        except (KeyError, TypeError, ValueError) as e:
            self._bad("goal status", e)

    def _on_result(self, msg: dict) -> None:
        try:
            st = msg["status"]
            track = self._ros1_goals.pop(st["goal_id"]["id"], None)
            if track is None:
                return
            result = msg.get("result") or {}
            state = _ROS1_STATUS.get(int(st["status"]), "LOST")
            code = int(result.get("error_code", 0) or 0) if isinstance(result, dict) else 0
            err = str(result.get("error_string", "")) if isinstance(result, dict) else ""
            track.finish(state if state in _TERMINAL else "LOST", code, err, str(st.get("text", "")))
        except (KeyError, TypeError, ValueError) as e:
            self._bad("goal result", e)

    def _on_feedback(self, msg: dict) -> None:
        track = self._goal
        try:
            if track is not None and msg["status"]["goal_id"]["id"] == track.goal_id:
                self.feedback = msg["feedback"]
        except (KeyError, TypeError) as e:
            self._bad("goal feedback", e)

    def _on_feedback_values(self, values) -> None:
        self.feedback = dict(values)

    def _on_tf(self, msg: dict, static: bool) -> None:
        arrival = time.monotonic()
        try:
            for t in msg["transforms"]:
                parent = t["header"]["frame_id"].lstrip("/")
                child = t["child_frame_id"].lstrip("/")
                stamp = self._stamp(t, arrival, observe=False)
                matrix = transform_to_matrix(t["transform"])
                self.tf.add(parent=parent, child=child, matrix=matrix, stamp=stamp, static=static)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            self._bad("tf", e)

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
            return self.tf.lookup(c.base_frame, c.camera_frame, stamp, c.tf_tolerance)
        except TfLookupError as e:
            if c.camera_transform:
                LOGGER.debug("camera pose from [ros] camera_transform: %s", e)
                return pose7_to_matrix(c.camera_transform)
            raise StaleData(
                f"no camera pose for the cloud: {e}; and no [ros] camera_transform to fall back on"
            ) from None

    def _on_cloud(self, msg: dict) -> None:
        arrival = time.monotonic()
        try:
            stamp = self._stamp(msg, arrival, observe=False)
        except (KeyError, TypeError, ValueError) as e:
            self._bad("point cloud", e)
            return
        with self._lock:
            self._cloud = (msg, stamp)
            self._changed.notify_all()

    def __repr__(self) -> str:
        return f"RosDriver(ws://{self.host}:{self.port}, connected={self.connected})"
