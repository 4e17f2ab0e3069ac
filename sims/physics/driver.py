"""A simulated PA-10 that behaves like a real arm's controller: ``SimDriver``.

The physics study's simulated arm (one scene of the native engine, `sims.physics.native.Scenes`:
the same compiled scene of `scene.randomize` from the seed, the same contacts, solver and
divergence detection), stepped live in a background thread and paced to the wall clock (``speed``
times real time). It offers what a ROS arm driver offers (`robots.interface.Driver`): joint states
and a flange wrench with time stamps, a joint trajectory follower, stop and recover, a protective
stop of its own (a raw force over ``protective_force``, a joint at its limit, or a physics state
that diverged: every divergence is detected, the last good state restored and the stop tripped)
and a depth camera on the wrist, ray cast by the native engine with the study's noise model
(`camera.image_from_hits`). Deterministic per seed for a given sequence of commands.

``Arm(SimDriver(...))`` is the ``sim`` robot of ``miil live``; ``miil bridge`` serves the same
driver over rosbridge. ``inject`` creates the faults the tests need (stale state, a force spike,
a protective stop): a simulator's fault injection, not a mock of anything.
"""

from __future__ import annotations

import collections
import threading
import time

import jax
import mujoco
import numpy as np

from robots import description, kinematics
from robots.interface import StaleData
from sims.physics import camera, env, native, scene

__all__ = ["SimDriver"]

FAULTS = ("stale_state", "stale_camera", "force_spike", "protective_stop", "ignore_commands")


class SimDriver:
    """CPU MuJoCo PA-10 with objects on a table, stepped in real time (see the module docstring).

    Args:
      seed: the scene (``sims.physics.scene.randomize`` of ``jax.random.key(seed)``) and the
        camera noise.
      objects: objects on the table (the study's kinds).
      speed: simulated seconds per wall-clock second (1: real time).
      camera_config: image size and noise (``sims.physics.camera.CameraConfig``).
      protective_force: N of raw force change that trips the arm's own protective stop.
      state_rate: Hz at which joint states and wrench are stamped (a real driver's publish rate).
      timestep: physics step (the study's 4 ms by default).
    """

    def __init__(
        self, seed: int = 0, *, objects: int = 4, speed: float = 1.0, camera_config=None,
        protective_force: float = 150.0, state_rate: float = 250.0, timestep: float = 0.004,
    ):  # fmt: skip
        if not speed > 0:
            raise ValueError(f"speed must be > 0; got {speed}")
        self.speed = float(speed)
        self.protective_force = float(protective_force)
        self.camera = camera_config or camera.CameraConfig(width=64, height=48)
        nominal, self.info = scene.make_scene(objects)
        params = jax.device_get(scene.randomize(jax.random.key(seed), nominal, self.info))
        self._world = native.Scenes(env.default_config(objects=objects, timestep=timestep), [params])
        self.model, self.data = self._world.models[0], self._world.datas[0]
        self.index = self.info.arm
        self._rays = camera.pixel_rays(self.camera)
        chain = description.arm_chain(self.model)
        self._pose_fn = jax.jit(lambda q: kinematics.camera_pose(chain, q))
        rgba, objects, config = np.array(self.model.geom_rgba), self.info.geom_object, self.camera
        self._image = jax.jit(lambda d, g, key: camera.image_from_hits(d, g, rgba, key, objects, config))
        self._key = jax.random.key(seed)
        self._frames = 0
        self._lock = threading.Lock()
        self._thread = None
        self._running = threading.Event()
        self._trajectory = None  # (joints (T, 7), times (T,) in sim time)
        self._hold = self.data.qpos[self.index.qpos].copy()
        self._protective = False
        self._faults: dict[str, tuple] = {}
        self._state_period = 1.0 / state_rate
        self._stamp = 0.0
        self._joints = self._hold.copy()
        self._wrench = np.zeros(6)
        self._history: collections.deque = collections.deque(maxlen=1024)  # every wrench reading
        self._tare = self._raw_force().copy()
        self.frame_objects: list[np.ndarray] = []  # (P,) true object of every pixel of recent frames
        self._wall0 = None
        self.lag_s = 0.0  # simulated seconds given up because the machine could not keep up
        self.faults_seen: list[str] = []  # what the simulated controller had to handle on its own
        self._good = (self.data.qpos.copy(), self.data.qvel.copy(), 0.0)

    # -- Driver ------------------------------------------------------------------------------
    def connect(self) -> None:
        if self._thread is not None:
            return
        self._running.set()
        self._wall0 = time.monotonic() - self.data.time / self.speed
        self._thread = threading.Thread(target=self._loop, name="sim-pa10", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._thread = None

    def now(self) -> float:
        with self._lock:
            return float(self.data.time)

    def joint_state(self):
        with self._lock:
            return self._joints.copy(), self._stamp

    def wrench(self):
        with self._lock:
            return self._wrench.copy(), self._stamp

    def wrenches(self, after: float):
        """Every wrench reading stamped after ``after`` (of the last 1024): ``(W (N, 6), stamps (N,))``."""
        with self._lock:
            got = [(w, t) for w, t in self._history if t > after]
        if not got:
            return np.zeros((0, 6)), np.zeros(0)
        return np.stack([w for w, _ in got]), np.array([t for _, t in got])

    def protective_stop(self) -> bool:
        with self._lock:
            return self._protective

    def send_trajectory(self, joints, times) -> None:
        joints, times = np.asarray(joints, float), np.asarray(times, float)
        with self._lock:
            ignore = self._faults.get("ignore_commands")
            if self._protective or (ignore is not None and ignore[0] <= self.data.time <= ignore[1]):
                return  # a real arm ignores motion commands in a protective stop
            self._trajectory = (joints, times + self.data.time)

    def stop(self) -> None:
        with self._lock:
            self._trajectory = None
            self._hold = self.data.qpos[self.index.qpos].copy()

    def recover(self) -> None:
        with self._lock:
            self._protective = False
            self._trajectory = None
            self._hold = self.data.qpos[self.index.qpos].copy()
            self._faults.pop("protective_stop", None)

    def cloud(self, after: float, timeout: float = 2.0):
        """Ray casts one frame from the wrist camera once the simulated clock has passed ``after``."""
        deadline = time.monotonic() + timeout
        camera_fault = self._faults.get("stale_camera")
        if camera_fault is not None and camera_fault[0] <= self.now() <= camera_fault[1]:
            time.sleep(timeout)  # the camera delivers nothing new
            raise StaleData(f"no camera frame after t = {after:.3f} s within {timeout} s")
        while self.now() <= after:
            if time.monotonic() > deadline:
                raise StaleData(f"no camera frame after t = {after:.3f} s within {timeout} s")
            time.sleep(0.002)
        with self._lock:
            pose = self._camera_pose()
            dist, geom = self._world.cast(pose[None], self._rays)
            stamp = float(self.data.time)
        key = jax.random.fold_in(self._key, self._frames)  # the study's sensor model, one key a frame
        self._frames += 1
        image = jax.device_get(self._image(dist[0, 0], geom[0, 0], key))
        self.frame_objects = [*self.frame_objects[-15:], np.asarray(image.object)]
        return np.asarray(image.points), np.asarray(image.colors), np.asarray(image.valid), stamp

    # -- faults and truth --------------------------------------------------------------------
    def inject(self, fault: str, duration: float = 0.0, force: float = 0.0, after: float = 0.0) -> None:
        """From ``after`` simulated seconds from now: ``stale_state`` (no new stamps for
        ``duration`` s), ``stale_camera`` (no new camera frame for ``duration`` s), ``force_spike``
        (``force`` N added along -z for ``duration`` s), ``ignore_commands`` (trajectories sent in
        the next ``duration`` s are dropped: a controller that does not move) or
        ``protective_stop`` (at once)."""
        if fault not in FAULTS:
            raise ValueError(f"fault must be one of {FAULTS}; got {fault!r}")
        with self._lock:
            begin = self.data.time + after
            if fault == "protective_stop":
                self._protective, self._trajectory = True, None
                self._hold = self.data.qpos[self.index.qpos].copy()
            self._faults[fault] = (begin, begin + duration, force)

    def object_positions(self) -> np.ndarray:
        """(objects, 3) position of every object's first part (ground truth)."""
        with self._lock:
            return np.array(
                [self.data.xpos[self.info.part_body[self.info.part_object == o][0]] for o in
                 range(1, self.info.num_objects + 1)]
            )  # fmt: skip

    def object_boxes(self) -> np.ndarray:
        """(objects, 2, 3) lower and upper corner of a box around each object's geoms (ground
        truth, from their bounding spheres)."""
        with self._lock:
            boxes = []
            for o in range(1, self.info.num_objects + 1):
                geoms = [g for g in self.info.object_geoms if self.info.geom_object[g] == o]
                centre, radius = self.data.geom_xpos[geoms], self.model.geom_rbound[geoms][:, None]
                boxes.append([(centre - radius).min(0), (centre + radius).max(0)])
            return np.asarray(boxes)

    # -- the simulation thread ---------------------------------------------------------------
    def _raw_force(self):
        a = self.index.force_adr
        return np.asarray(self.data.sensordata[a : a + 3], float)

    def _camera_pose(self):
        """(4, 4) pose of the wrist camera now (the study's camera model)."""
        q = np.asarray(self.data.qpos[self.index.qpos], np.float32)
        return np.asarray(self._pose_fn(q), float)

    def _target(self, t):
        if self._trajectory is None:
            return self._hold
        joints, times = self._trajectory
        if t >= times[-1]:
            self._hold, self._trajectory = joints[-1].copy(), None
            return self._hold
        if t <= times[0]:
            return joints[0]
        return np.array([np.interp(t, times, joints[:, j]) for j in range(joints.shape[1])])

    def _step(self):
        """One physics step under the lock (the controller, the protective stop, the readings)."""
        d, idx = self.data, self.index
        target = self._hold if self._protective else self._target(d.time)
        if not self._world.step(0, target):
            self._diverged()
            return
        if int(round(d.time / self.model.opt.timestep)) % 50 == 0:
            self._good = (d.qpos.copy(), d.qvel.copy(), float(d.time))
        force = self._raw_force() - self._tare
        spike = self._faults.get("force_spike")
        if spike is not None:
            if spike[0] <= d.time <= spike[1]:
                force = force + np.array([0.0, 0.0, -spike[2]])
            elif d.time > spike[1]:
                self._faults.pop("force_spike")
        q = d.qpos[idx.qpos]
        at_limit = np.any((q <= idx.lower + 1e-3) | (q >= idx.upper - 1e-3))
        if np.linalg.norm(force) > self.protective_force or at_limit:
            if not self._protective:
                self._protective, self._trajectory = True, None
                self._hold = q.copy()
        stale = self._faults.get("stale_state")
        if stale is not None and d.time > stale[1]:
            self._faults.pop("stale_state")
            stale = None
        frozen = stale is not None and d.time >= stale[0]
        if not frozen and d.time - self._stamp >= self._state_period - 1e-9:
            self._stamp = float(d.time)
            self._joints = q.copy()
            self._wrench = np.concatenate([force, np.zeros(3)])
            self._history.append((self._wrench, self._stamp))

    def _diverged(self) -> None:
        """The native engine found the state unstable (it never resets one silently): restore the
        last good state at rest, hold the arm, and trip the protective stop, as a real arm's
        controller would on a fault. Every divergence is recorded in `faults_seen`."""
        qpos, _, t = self._good
        d = self.data
        d.qpos[:], d.qvel[:], d.time = qpos, 0.0, t + self.model.opt.timestep
        for w in d.warning:
            w.number = 0
        self._world.unstable[0] = False
        mujoco.mj_forward(self.model, d)
        self._protective, self._trajectory = True, None
        self._hold = d.qpos[self.index.qpos].copy()
        self.faults_seen.append(f"physics unstable at t = {t:.3f} s: state restored, protective stop")

    def _loop(self):
        """Steps physics to keep up with ``speed`` x the wall clock; the lock is taken per step,
        so readers never wait long. If the machine cannot keep up, the clock slows down instead
        of the simulation running ever later (``lag_s`` says how much time was given up)."""
        dt = self.model.opt.timestep
        while self._running.is_set():
            target = (time.monotonic() - self._wall0) * self.speed
            done = 0
            while self.data.time < target and done < 20:
                with self._lock:
                    self._step()
                done += 1
            behind = target - self.data.time
            if behind > 0.25 * self.speed:
                self._wall0 += behind / self.speed
                self.lag_s += behind
            time.sleep(0.0 if done else dt / self.speed / 2)
