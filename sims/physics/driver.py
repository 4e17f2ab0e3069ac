"""A simulated arm (the PA-10, or any arm description: ``arm="ur5e"``) that behaves like a real arm's
controller: ``SimDriver``.

The physics study's simulated arm (one scene of the native engine, `sims.physics.native.Scenes`:
the same compiled scene of `scene.randomize` from the seed, the same contacts, solver and
divergence detection), stepped live in a background thread and paced to the wall clock (``speed``
times real time). It offers what a ROS arm driver offers (`robots.interface.Driver`): joint states
and a flange wrench with time stamps, a joint trajectory follower, stop and recover, a protective
stop of its own (a raw force over ``protective_force``, a joint at its limit, or a physics state
that diverged: every divergence is detected, the last good state restored and the stop tripped)
and a depth camera on the wrist, ray cast by the native engine with the study's noise model
(`camera.image_from_hits`). Deterministic per seed for a given sequence of commands.

``Executor(SimDriver(...))`` is the ``sim`` robot of ``miil live``; ``miil bridge`` serves the same
driver over rosbridge. ``inject`` creates the faults the tests need (stale state, a force spike,
a protective stop): a simulator's fault injection, not a mock of anything.
"""

from __future__ import annotations

import threading
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from robots import description, kinematics
from robots.interface import Driver, GroundTruth, NamedJoints, SafetyViolation, StaleData, WorldSnapshot
from robots.wrench import WrenchHistory
from sims.physics import camera, env, loop, native, scene

__all__ = ["SimDriver"]

FAULTS = (
    "stale_state", "stale_camera", "force_spike", "protective_stop", "ignore_commands", "drop_frames",
    "at_limit",
)  # fmt: skip
LIMIT_TRIP = 1e-3  # rad: a joint this close to its hard stop trips the protective stop
LIMIT_MARGIN = 5e-3  # rad: a trajectory's waypoints must stay this far inside the joint ranges
START_TOLERANCE = 0.05  # rad: a trajectory starting now must start this close to where the arm is
RECOVER_INSIDE = 0.02  # rad: recover() moves a joint at its limit this far back inside


class SimDriver(Driver, NamedJoints, WorldSnapshot, GroundTruth):
    """CPU MuJoCo arm with objects on a table, stepped in real time (see the module docstring).

    A ``robots.interface.Driver`` with three of its optional abilities, declared: ``NamedJoints``
    (``joint_names``), ``WorldSnapshot`` (``world_state``, ``restore_world``) and ``GroundTruth``
    (``object_positions``, ``segment_truth``: the simulator's truth).

    Args:
      seed: the scene (``sims.physics.scene.randomize`` of ``jax.random.key(seed)``) and the
        camera noise.
      arm: the arm (``robots.description.load``: ``"pa10"``, the default, ``"ur5e"`` or a path to
        an arm's MJCF); its joints are ``joint_names``, every joint array has their number.
      objects: objects on the table (the study's kinds).
      speed: simulated seconds per wall-clock second (1: real time).
      camera_config: image size and noise (``sims.physics.camera.CameraConfig``).
      protective_force: N of raw force change that trips the arm's own protective stop.
      state_rate: Hz at which joint states and wrench are stamped (a real driver's publish rate).
      timestep: physics step (the study's 4 ms by default).
    """

    def __init__(
        self, seed: int = 0, *, objects: int = 4, speed: float = 1.0, camera_config=None,
        protective_force: float = 150.0, state_rate: float = 250.0, timestep: float = 0.004, arm="pa10",
    ):  # fmt: skip
        if not speed > 0:
            raise ValueError(f"speed must be > 0; got {speed}")
        self.speed = float(speed)
        self.protective_force = float(protective_force)
        self.camera = camera_config or camera.CameraConfig()
        self.arm = description.load(arm)
        nominal, self.info = scene.make_scene(objects, self.arm)
        params = jax.device_get(scene.randomize(jax.random.key(seed), nominal, self.info))
        config = env.default_config(objects=objects, timestep=timestep)
        self._world = native.Scenes(config, [params], arm=self.arm)
        self.model, self.data = self._world.models[0], self._world.datas[0]
        self.index = self.info.arm
        self._rays = camera.pixel_rays(self.camera)
        chain = description.arm_chain(self.model)
        self._pose_fn = jax.jit(lambda q: kinematics.camera_pose(chain, q))
        rgba, objects, config = np.array(self.model.geom_rgba), self.info.geom_object, self.camera
        self._image = jax.jit(
            lambda d, g, key: camera.image_from_hits(
                dist=d, geom=g, geom_rgba=rgba, key=key, geom_object=objects, config=config
            )
        )
        self._key = jax.random.key(seed)
        self._frames = 0
        self._lock = threading.Lock()
        self._thread = None
        self._running = threading.Event()
        self._trajectory = None  # (joints (T, J), times (T,) in sim time)
        self._hold = self.data.qpos[self.index.qpos].copy()
        self._protective = False
        self._backing_off = None  # (J,) where recover() moves joints at a limit back to
        self._force_now = np.zeros(3)
        self._faults: dict[str, tuple] = {}
        self._state_period = 1.0 / state_rate
        self._stamp = 0.0
        self._joints = self._hold.copy()
        self._wrench = np.zeros(6)
        self._history = WrenchHistory()  # every wrench reading, for wrenches(after)
        self._tare = self._raw_force().copy()
        self._recent: list[tuple] = []  # (object (P,), geom (P,)) of every pixel of the recent frames
        self._wall0 = None
        self.lag_s = 0.0  # simulated seconds given up because the machine could not keep up
        self.faults_seen: list[str] = []  # what the simulated controller had to handle on its own
        self._good = (self.data.qpos.copy(), self.data.qvel.copy(), 0.0)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The arm's joints, in the order of every joint array (``miil bridge`` publishes them)."""
        return self.arm.joint_names

    # -- Driver ------------------------------------------------------------------------------
    def connect(self) -> None:
        """Starts the simulation thread (the clock runs from where it stopped); idempotent."""
        if self._thread is not None:
            return
        self._running.set()
        self._wall0 = time.monotonic() - self.data.time / self.speed
        self._thread = threading.Thread(target=self._loop, name=f"sim-{self.arm.name}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stops the simulation thread (waits up to 5 s for it); idempotent."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._thread = None

    def now(self) -> float:
        """The simulated time, s (the driver's clock)."""
        with self._lock:
            return float(self.data.time)

    def joint_state(self):
        """The latest ``(joints (J,) rad, stamp)``, stamped at ``state_rate``."""
        with self._lock:
            return self._joints.copy(), self._stamp

    def wrench(self):
        """The latest ``(force and torque (6,), stamp)`` of the flange sensor."""
        with self._lock:
            return self._wrench.copy(), self._stamp

    def wrenches(self, after: float):
        """Every wrench reading stamped after ``after`` (of the last 1024): ``(W (N, 6), stamps (N,))``."""
        return self._history.after(after)

    def protective_stop(self) -> bool:
        """Whether the arm's own protective stop has tripped (cleared by ``recover``)."""
        with self._lock:
            return self._protective

    def check_trajectory(self, joints, times, start=None) -> str:
        """Why the controller refuses a trajectory ("" if it accepts it), as a real one does:
        shapes and finite values, times >= 0 and non-decreasing, every waypoint at least
        ``LIMIT_MARGIN`` inside the joint ranges, every joint within its speed limit between
        waypoints (the arm's speed limits) and from ``start`` (the joints now) to the first
        one (a first waypoint at time 0 must be within ``START_TOLERANCE`` of ``start``)."""
        joints, times = np.asarray(joints, float), np.asarray(times, float)
        n, names, speed_limits = self.index.num_joints, self.arm.joint_names, self.index.speed_limits
        if joints.ndim != 2 or joints.shape[1] != n or times.shape != (joints.shape[0],) or not len(times):
            return f"a trajectory needs joints (T, {n}) and times (T,); got {joints.shape} and {times.shape}"
        if not (np.all(np.isfinite(joints)) and np.all(np.isfinite(times))):
            return "non-finite joints or times"
        if times[0] < 0 or np.any(np.diff(times) < 0):
            return "times must be >= 0 and non-decreasing"
        lower, upper = self.index.lower + LIMIT_MARGIN, self.index.upper - LIMIT_MARGIN
        out = (joints < lower) | (joints > upper)
        if out.any():
            t, j = np.argwhere(out)[0]
            return (f"{names[j]} at waypoint {t}: {joints[t, j]:.4f} rad outside its range "
                    f"[{lower[j]:.4f}, {upper[j]:.4f}]")  # fmt: skip
        path, stamps = joints, times
        if start is not None:
            gap = np.abs(joints[0] - start)
            if times[0] <= 0 and gap.max() > START_TOLERANCE:
                j = int(gap.argmax())
                return (f"the first waypoint is {gap[j]:.4f} rad from {names[j]}'s position at time 0 "
                        f"(tolerance {START_TOLERANCE} rad)")  # fmt: skip
            if times[0] > 0:
                path, stamps = np.concatenate([start[None], joints]), np.concatenate([[0.0], times])
        step, dt = np.abs(np.diff(path, axis=0)), np.diff(stamps)[:, None]
        moving = step > 1e-9
        speed = np.where(moving, step / np.where(dt > 0, dt, 1.0), 0.0)
        speed = np.where(moving & (dt <= 0), np.inf, speed)
        over = speed > speed_limits * (1 + 1e-6)
        if over.any():
            t, j = np.argwhere(over)[0]
            return (f"{names[j]} at {speed[t, j]:.3f} rad/s between waypoints {t} and {t + 1}: over its "
                    f"speed limit {speed_limits[j]} rad/s")  # fmt: skip
        return ""

    def send_trajectory(self, joints, times) -> None:
        """Follows the trajectory from now on; raises ``SafetyViolation`` with the reason when the
        controller refuses it (:meth:`check_trajectory`), and ignores it in a protective stop."""
        joints, times = np.asarray(joints, float), np.asarray(times, float)
        with self._lock:
            ignore = self._faults.get("ignore_commands")
            if self._protective or (ignore is not None and ignore[0] <= self.data.time <= ignore[1]):
                return  # a real arm ignores motion commands in a protective stop
            why = self.check_trajectory(joints, times, start=self.data.qpos[self.index.qpos])
            if why:
                self.faults_seen.append(f"trajectory refused: {why}")
                raise SafetyViolation(f"the controller refused the trajectory: {why}")
            self._trajectory = (joints, times + self.data.time)

    def stop(self) -> None:
        """Drops the trajectory and holds the joints where they are now."""
        with self._lock:
            self._trajectory = None
            self._hold = self.data.qpos[self.index.qpos].copy()

    def recover(self) -> None:
        """Clears a protective stop. A joint at (or past) its limit is first moved back
        ``RECOVER_INSIDE`` inside its range, slowly, with the limit stop suspended for that joint
        while it moves inwards; a force still over ``protective_force`` refuses the recovery
        (``SafetyViolation``, saying why) and the stop stays."""
        with self._lock:
            force = float(np.linalg.norm(self._force_now))
            if force > self.protective_force:
                raise SafetyViolation(
                    f"cannot recover: the force is {force:.1f} N, over the protective limit "
                    f"{self.protective_force} N; free the arm first"
                )
            q = self.data.qpos[self.index.qpos].copy()
            lower, upper = self.index.lower + RECOVER_INSIDE, self.index.upper - RECOVER_INSIDE
            inside = np.clip(q, lower, upper)
            self._protective = False
            self._faults.pop("protective_stop", None)
            self._faults.pop("at_limit", None)
            if np.array_equal(inside, q):
                self._trajectory, self._hold, self._backing_off = None, q, None
                return
            seconds = max(0.5, float(np.max(np.abs(inside - q) / (0.2 * self.index.speed_limits))))
            t = float(self.data.time)
            self._trajectory = (np.stack([q, inside]), np.array([t, t + seconds]))
            self._hold = inside
            self._backing_off = inside  # the limit check spares joints moving back inside
            self.faults_seen.append(f"recover: joints moved back inside their ranges over {seconds:.2f} s")

    def cloud(self, after: float, timeout: float = 2.0):
        """Ray casts one frame from the wrist camera once the simulated clock has passed ``after``."""
        deadline = time.monotonic() + timeout
        drop = self._faults.get("drop_frames")
        if drop is not None:
            skip, frames = drop
            if skip > 0:
                self._faults["drop_frames"] = (skip - 1, frames)
            else:
                if frames <= 1:
                    self._faults.pop("drop_frames")
                else:
                    self._faults["drop_frames"] = (0, frames - 1)
                raise StaleData(f"no camera frame after t = {after:.3f} s (the camera dropped it)")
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
        self._recent = [*self._recent[-15:], (np.asarray(image.object), np.asarray(image.geom))]
        return np.asarray(image.points), np.asarray(image.colors), np.asarray(image.valid), stamp

    # -- the world's state (resume) -----------------------------------------------------------
    def world_state(self) -> dict:
        """The simulated world now, exactly: MuJoCo's full float64 integration state
        (``mj_getState``: time, positions, velocities, controls, warm start) and the controller's
        own state (where it holds the arm, its protective stop, the force tare, the camera's frame
        count). Plain JSON values; :meth:`restore_world` sets a driver of the same seed and
        objects back to it, so a resumed session continues in the world it left."""
        with self._lock:
            return {
                "mujoco": self._world.state()[0].tolist(),
                "hold": self._hold.tolist(),
                "protective": bool(self._protective),
                "tare": self._tare.tolist(),
                "frames": int(self._frames),
                "objects": int(self.info.num_objects),
                "arm": self.arm.name,
            }

    def restore_world(self, saved: dict) -> None:
        """Sets the world to ``saved`` (from :meth:`world_state`); any trajectory is dropped and the
        arm holds where the saved controller held it. Raises ``ValueError`` for a state of another
        scene (its size or object count differ)."""
        states = np.asarray(saved["mujoco"], float)
        size = mujoco.mj_stateSize(self.model, native.STATE)
        arm = saved.get("arm", "pa10")  # states saved before arms were chosen are the PA-10's
        if states.shape != (size,) or saved.get("objects") != self.info.num_objects or arm != self.arm.name:
            raise ValueError(
                f"saved world state is not of this scene ({states.shape[0]} values, "
                f"{saved.get('objects')} objects, arm {arm}; this one has {size} values, "
                f"{self.info.num_objects}, arm {self.arm.name})"
            )
        if not np.all(np.isfinite(states)):
            raise ValueError("saved world state has non-finite values")
        with self._lock:
            self._world.restore(states[None], np.zeros(1, bool))
            d = self.data
            self._hold = np.asarray(saved["hold"], float).copy()
            self._protective = bool(saved["protective"])
            self._tare = np.asarray(saved["tare"], float).copy()
            self._frames = int(saved["frames"])
            self._trajectory = None
            self._good = (d.qpos.copy(), d.qvel.copy(), float(d.time))
            self._stamp = float(d.time)
            self._joints = d.qpos[self.index.qpos].copy()
            self._wrench = np.zeros(6)
            self._history.clear()
            self._recent = []
            if self._wall0 is not None:  # running: pace from the restored clock on
                self._wall0 = time.monotonic() - d.time / self.speed

    # -- faults and truth --------------------------------------------------------------------
    def inject(
        self, fault: str, duration: float = 0.0, force: float = 0.0, after: float = 0.0, *,
        frames: int = 1, skip: int = 0,
    ) -> None:  # fmt: skip
        """From ``after`` simulated seconds from now: ``stale_state`` (no new stamps for
        ``duration`` s), ``stale_camera`` (no new camera frame for ``duration`` s), ``force_spike``
        (``force`` N added along -z for ``duration`` s), ``ignore_commands`` (trajectories sent in
        the next ``duration`` s are dropped: a controller that does not move) or
        ``protective_stop`` (at once); ``at_limit`` (at once: joint1 turned against its upper
        hard stop, which trips the protective stop); ``drop_frames``: of the next camera requests, after
        ``skip`` that are served, ``frames`` fail at once with ``StaleData``."""
        if fault not in FAULTS:
            raise ValueError(f"fault must be one of {FAULTS}; got {fault!r}")
        if fault == "drop_frames":
            with self._lock:
                self._faults[fault] = (int(skip), int(frames))
            return
        if fault == "at_limit":  # joint1 turned against its upper hard stop (as by a collision)
            with self._lock:
                d, idx = self.data, self.index
                q = d.qpos[idx.qpos].copy()
                q[0] = idx.upper[0] - LIMIT_TRIP / 2
                d.qpos[idx.qpos], d.qvel[idx.dof] = q, 0.0
                mujoco.mj_forward(self.model, d)
                self._trajectory, self._hold = None, q
                self._faults[fault] = (d.time, d.time, 0.0)
            return
        with self._lock:
            begin = self.data.time + after
            if fault == "protective_stop":
                self._protective, self._trajectory = True, None
                self._hold = self.data.qpos[self.index.qpos].copy()
            self._faults[fault] = (begin, begin + duration, force)

    def segment_truth(self, obs, labels, cfg) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth of every segment of the latest look, as the physics study fixes it
        (`sims.physics.loop.segment_truth`: the majority object of a segment's points, from the geoms
        their rays hit, a point on the arm counted as the table's; a segment with too few points,
        mostly table or of mixed objects is not evaluated).

        Args:
          obs: the ``episode.Observation`` of the last ``V`` frames this camera took, in the order
            taken (``V`` is ``obs.index``'s length over the pixels of a frame).
          labels: (N,) the segment of every point of ``obs.cloud`` (``Segmentation.labels``).
          cfg: the session's ``episode.EpisodeConfig`` (its ``segments`` and ``min_points``).

        Returns:
          g (K,) int, the object of each segment (0: the table), and evaluated (K,) bool.
        """
        pixels = self.camera.width * self.camera.height
        views = np.asarray(obs.index).size // pixels
        recent = self._recent[-views:]
        if views < 1 or len(recent) < views:
            raise ValueError(f"the observation needs {views} frames of this camera; {len(recent)} were taken")
        objects, geoms = (np.stack(a) for a in zip(*recent, strict=True))
        images = camera.Image(
            points=None,
            colors=None,
            valid=None,
            depth=None,
            geom=jnp.asarray(geoms),
            object=jnp.asarray(objects),
        )
        g, evaluated, _ = loop.segment_truth(
            env=_SceneTruth(self.info),
            cfg=loop.LoopConfig(episode=cfg),
            images=images,
            obs=obs,
            labels=jnp.asarray(labels),
        )
        return np.asarray(g), np.asarray(evaluated)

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
        if not self._world.advance(0, target):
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
        self._force_now = force
        q = d.qpos[idx.qpos]
        at_limit = (q <= idx.lower + LIMIT_TRIP) | (q >= idx.upper - LIMIT_TRIP)
        if self._backing_off is not None:  # recovering: a joint on its way back inside is spared
            inside = (q >= idx.lower + LIMIT_TRIP) & (q <= idx.upper - LIMIT_TRIP)
            if inside.all() and self._trajectory is None:
                self._backing_off = None
            else:
                at_limit = at_limit & (np.abs(q - self._backing_off) > RECOVER_INSIDE + 0.05)
        at_limit = bool(np.any(at_limit))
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
            self._history.append(self._wrench, self._stamp)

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


class _SceneTruth:
    """What `loop.segment_truth` asks of a scene, for a driver's scene: `env.PushSetup`'s own ground
    truth (its object count, its parts, the object and part of every pixel), read from ``info``."""

    def __init__(self, info):
        self.info = info

    num_objects = env.PushSetup.num_objects
    num_parts = env.PushSetup.num_parts
    point_truth = env.PushSetup.point_truth
