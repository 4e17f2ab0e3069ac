"""A live session's steps (``miil live``): the first look, a push and what it did, a fresh look.

    session = Session(options, cfg, robot, driver, sinks)   # studies.live_options.LiveOptions
    session.run(records, setting)                          # after the log's records (none: afresh)

``Session`` holds what lasts between steps (the episode, the latest look, why the next step must
look afresh, the pushes the envelope refused since the last look) and says what happened to its
sinks (``studies.results.live_sinks``: the log, Rerun, PNGs, the console); it writes nothing
itself. A step (``push``): every candidate push of the segments aimed from the last look, each the
aim kept checked by the arm (``Robot.check``: IK and the whole envelope, nothing sent), the most
informative feasible one chosen, pushed, and the scene looked at again: the movement seen is
learnt from (``miil_jax.episode``). A dropped link is waited for (``--reconnect-timeout``); a push
whose look failed is logged ``unknown`` and the scene looked at afresh before the next.

What a driver can do beyond ``robots.interface.Driver`` is asked with ``isinstance``: a
``GroundTruth`` (the simulator) gives the objects under the segments, so every step is scored; a
``WorldSnapshot`` logs the world to resume in; a ``Reconnecting`` driver rebuilds its link while
the session waits for it.
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from miil_jax import episode, model, planner
from miil_jax.perception import REJECTIONS, Segmentation
from robots.interface import (
    GroundTruth,
    NotConnected,
    PushCommand,
    PushStatus,
    Reconnecting,
    RobotError,
    SafetyViolation,
    WorldSnapshot,
)
from studies.live_options import LiveOptions
from studies.results.live_log import (
    counts_digest,
    push_record,
    segmentation_from,
    segmentation_record,
    step_record,
    steps_of,
)
from studies.results.live_sinks import Frame, Sink, rejections

__all__ = [
    "APPROACH", "LENGTH", "VIEWS", "PushChoice", "Session", "Steps", "checkpoint", "passed_over", "rebuild",
    "views_of",
]  # fmt: skip

VIEWS = ((0.3, 0.0, 0.6), (0.35, -0.3, 0.5), (0.35, 0.3, 0.5))  # camera positions, as the study's
LENGTH, APPROACH = 0.06, 0.05  # m: the push past the contact, and the free travel before it


def views_of(cloud) -> episode.Views:
    """A base-frame ``hw.PointCloud`` as ``episode.Views`` (camera-frame points and poses)."""
    return episode.Views(
        jnp.asarray(cloud.in_camera_frames(), jnp.float32), jnp.asarray(cloud.colors, jnp.float32),
        jnp.asarray(cloud.valid, bool), jnp.asarray(cloud.camera_poses, jnp.float32),
    )  # fmt: skip


class Steps:
    """The jitted perception-level steps (compiled once per session; shapes are fixed)."""

    def __init__(self, cfg: episode.EpisodeConfig):
        self.cfg = cfg
        self.prepare = jax.jit(lambda v, k: episode.prepare(cfg, v, k))
        self.begin = jax.jit(lambda o, k: episode.begin(cfg, o, k))
        self.track = jax.jit(lambda ep, o: episode.track(cfg, ep, o))
        self.learn = jax.jit(lambda ep, v, moved, seg: episode.learn(cfg, ep, v, moved, seg))
        self.scores = jax.jit(lambda ep: planner.scores(ep.planner))
        # Aimed from the cloud the segments were last tracked in, as the physics study aims them.
        self.candidates = jax.jit(
            lambda ep, cloud: episode.candidates(cfg, ep, length=LENGTH, approach=APPROACH, cloud=cloud)
        )
        self.select = jax.jit(lambda ep, k, f, informed: episode.select(cfg, ep, k, f, informed))


def checkpoint(cancel) -> None:
    """Raises ``KeyboardInterrupt`` once ``cancel`` is set (a signal that Python's callbacks lost)."""
    if cancel.is_set():
        raise KeyboardInterrupt


class PushChoice(NamedTuple):
    """A step's chosen push and what the others were (every list and array of all K segments)."""

    pushed: int
    command: PushCommand
    reasons: list  # why each push was rejected (perception.REJECTIONS, ARM_REJECTIONS), "ok" if not
    refusals: list  # the arm's answer (Robot.check) where the push was a candidate, else None
    feasible: np.ndarray  # (K,) bool
    scores: np.ndarray  # (K,) expected gains
    passed: list  # passed_over


@dataclasses.dataclass
class _Push:
    """What a step's push did, filled in as it runs (an interrupt logs what was known)."""

    moved: np.ndarray  # (K,) bool: the segments seen to move
    report: object = None  # robots.interface.PushReport once the arm answered
    outcome: str = "interrupted"  # studies.results.live_log.OUTCOMES
    look_error: str = ""  # why the look after the push failed
    lost: NotConnected | None = None  # the link lost during the push and not back in time


class Session:
    """One ``miil live`` session (module docstring) on ``robot`` (an ``hw.executor.Executor`` of
    ``driver``), its outputs ``sinks``."""

    def __init__(self, options: LiveOptions, cfg: episode.EpisodeConfig, robot, driver, sinks: list[Sink]):
        self.options, self.cfg, self.robot, self.driver, self.sinks = options, cfg, robot, driver, sinks
        self.steps = Steps(cfg)
        self.key = jax.random.key(options.seed)
        self.informed = options.policy == "informed"
        self.ep = self.obs = None  # the episode and the latest look
        self.stale = None  # why the next step looks afresh first ("resume", "unknown outcome"), or None
        self.truth = None  # (g (K,), evaluated (K,)) of the first look, where the driver knows it
        self.refused = np.zeros(cfg.segments, bool)  # pushes the envelope rejected since the last look

    def run(self, records: list[dict], setting: dict) -> None:
        """The steps after the log's ``records`` up to ``--actions`` (none logged: from the first look,
        whose ``begin`` record keeps ``setting``)."""
        done = len(steps_of(records))
        if records:
            self.resume(records)
        else:
            self.first_look(setting)
        for step in range(done + 1, self.options.actions + 1):
            checkpoint(self.robot.cancel)
            if self.stale is not None:
                self.reobserve(step)
            if not self.push(step):
                break

    # ------------------------------------------------------------------------- the looks
    def _look(self, k: int):
        """The views merged into an ``episode.Observation`` (key ``k``) and the seconds it took."""
        t0 = time.perf_counter()
        cloud = self.robot.observe(VIEWS)
        t_observe = time.perf_counter() - t0
        return self.steps.prepare(views_of(cloud), jax.random.fold_in(self.key, k)), t_observe

    def first_look(self, setting: dict) -> None:
        """The first look, segmented: the ``begin`` record (the truth where the driver knows it)."""
        obs, t_observe = self._retry(lambda: self._look(0), 0, logged=False)  # nothing logged yet
        ep = self.steps.begin(obs, jax.random.fold_in(self.key, 1))
        self._say_if_sparse(obs, ep.segmentation, "the first look")
        if isinstance(self.driver, GroundTruth):
            g, evaluated = self.driver.segment_truth(obs, ep.segmentation.labels, self.cfg)
            self.truth = (g, evaluated & np.asarray(ep.segmentation.reliable))  # reliable segments only
        cfg, arm, truth = self.cfg, self.robot.description, self.truth
        aim = None if cfg.aim is None else cfg.aim._asdict()
        begin = {
            "kind": "begin", "setting": setting,
            "episode_config": {**cfg._asdict(), "aim": aim, "learning": cfg.learning.as_dict()},
            "arm": {"name": arm.name, "joint_names": list(arm.joint_names)},
            "segmentation": segmentation_record(ep.segmentation), "timings": {"observe_s": t_observe},
            "truth": None if truth is None else {"objects": truth[0], "evaluated": truth[1]},
            "points": int(np.asarray(obs.cloud.valid).sum()),
            "world": self._world(), "object_positions": self._positions(),
        }  # fmt: skip
        if truth is not None:
            begin["error"] = self._error(ep)
        self.ep, self.obs = ep, obs
        for sink in self.sinks:
            sink.begun(begin, Frame(0, obs, ep))

    def resume(self, records: list[dict]) -> None:
        """The episode the log's ``records`` end in; the next step looks afresh first (nothing between
        the sessions is credited to a push)."""
        self.ep = rebuild(records, self.steps, self.cfg)
        self.stale = "resume"
        truth = records[0].get("truth")
        if truth is not None:
            self.truth = (np.asarray(truth["objects"]), np.asarray(truth["evaluated"], bool))

    def reobserve(self, step: int) -> None:
        """A new baseline before ``step``: looked at and tracked, never learnt from."""
        obs, t_observe = self._retry(lambda: self._look(3000 + step), step)
        seg, _ = self.steps.track(self.ep, obs)
        self._say_if_sparse(obs, seg, f"the look before step {step}")
        self.ep, self.obs = self.ep._replace(segmentation=seg), obs
        record = {
            "kind": "observe", "before_step": step, "why": self.stale,
            "segmentation": segmentation_record(seg), "points": int(np.asarray(obs.cloud.valid).sum()),
            "timings": {"observe_s": t_observe}, "object_positions": self._positions(),
        }  # fmt: skip
        for sink in self.sinks:
            sink.looked(record)
        self.stale = None
        self.refused[:] = False

    # ------------------------------------------------------------------------- a push
    def push(self, step: int) -> bool:
        """Step ``step``: choose, push, look, learn, and the step's record. False: the session stops
        here (no feasible push, or the arm in a protective stop)."""
        t0 = time.perf_counter()
        choice = self._choose(step)
        if choice is None:
            return False
        v, command = choice.pushed, choice.command
        timings = {"choose_s": time.perf_counter() - t0}
        intent = {"kind": "push", "step": step, "pushed": v, "push": push_record(command)}  # before it runs
        for sink in self.sinks:
            sink.pushing(intent, choice.passed)
        done = _Push(moved=np.zeros(self.cfg.segments, bool))
        try:
            self._execute(step, choice, done, timings)
        except KeyboardInterrupt:
            self.robot.stop()
            record = step_record(step, v, "interrupted", done.moved, choice.feasible, choice.scores, command,
                                 done.report, self.ep, timings)  # fmt: skip
            record.update(reasons=choice.reasons, arm_refusals=choice.refusals, passed_over=choice.passed,
                          world=self._world(), object_positions=self._positions())  # fmt: skip
            if self.truth is not None:
                record["error"] = self._error(self.ep)
            for sink in self.sinks:
                sink.kept(record)
            raise
        self._record(step, choice, done, timings)
        if done.lost is not None:  # logged complete; the arm did not come back: end as before the next push
            raise done.lost
        if done.report.status is PushStatus.PROTECTIVE_STOP:
            self._note("miil live: the arm is in a protective stop; recover it, then --resume")
            return False
        return True

    def _choose(self, step: int) -> PushChoice | None:
        """The most informative feasible push (the paper's III-F: an infeasible or dangerous push is
        never chosen; the next most informative feasible one is), or None where none is feasible.
        Every push the aim kept is planned and checked by the arm (IK reachability and the whole
        envelope, from the joints now), nothing sent."""
        push = self.steps.candidates(self.ep, self.obs.cloud)
        reasons = [REJECTIONS[i] for i in np.asarray(push.reason).tolist()]
        commands = [PushCommand(np.asarray(push.contact[i], float), np.asarray(push.direction[i], float),
                                length=LENGTH, approach=APPROACH, speed=self.options.push_speed)
                    for i in range(self.cfg.segments)]  # fmt: skip
        candidates = np.asarray(push.feasible) & ~self.refused
        # No fresh joint state to plan from: wait for the arm, then check again.
        refusals = self._retry(lambda: _arm_refusals(self.robot, commands, candidates), step)
        for i, why in enumerate(refusals):
            if why:
                reasons[i] = "unreachable" if why.startswith("ik:") else "envelope"
        feasible = candidates & np.array([not w for w in refusals])
        if not feasible.any():
            self._note(f"miil live: no feasible push ({rejections(reasons)}, the others refused by the "
                       "controller since the last look); stopping")  # fmt: skip
            return None
        k_step = jax.random.fold_in(self.key, 1000 + step)
        scores = np.asarray(self.steps.scores(self.ep))
        v = int(self.steps.select(self.ep, k_step, jnp.asarray(feasible), self.informed))
        passed = passed_over(v, scores, feasible, reasons, refusals, self.refused) if self.informed else []
        return PushChoice(v, commands[v], reasons, refusals, feasible, scores, passed)

    def _execute(self, step: int, choice: PushChoice, done: _Push, timings: dict) -> None:
        """Pushes ``choice`` and looks at what it did, filling in ``done`` and ``timings``; learns
        from the movement seen."""
        t0 = time.perf_counter()
        done.report = report = self.robot.execute(choice.command)
        timings["execute_s"] = time.perf_counter() - t0
        ran = report.status is not PushStatus.REJECTED  # a rejected push sent nothing: no action
        done.outcome = "observed" if ran else "rejected"
        if ran and report.status is PushStatus.COMMS_LOST and self.options.reconnect_timeout > 0:
            # The link dropped during the push: wait for it here, read the arm's state back (the
            # link record), then resolve the step by looking (observed) or, failing that, unknown.
            try:
                self._wait_for_link(step, NotConnected(report.reason), during=True)
            except NotConnected as e:
                done.lost, done.outcome, done.look_error = e, "unknown", f"NotConnected: {e}"
        if not ran or done.lost is not None:
            return
        checkpoint(self.robot.cancel)
        try:
            obs, timings["observe_s"] = self._look(2000 + step)
        except RobotError as e:  # the push ran; what it did is unknown
            done.outcome, done.look_error = "unknown", f"{type(e).__name__}: {e}"
            return
        checkpoint(self.robot.cancel)
        t0 = time.perf_counter()
        self.obs = obs
        seg, seen = self.steps.track(self.ep, obs)
        self._say_if_sparse(obs, seg, f"the look after step {step}")
        done.moved = np.asarray(seen.moved)
        learnt = self.steps.learn(self.ep, choice.pushed, jnp.asarray(done.moved), seg)
        self.ep = jax.block_until_ready(learnt)
        timings["learn_s"] = time.perf_counter() - t0

    def _record(self, step: int, choice: PushChoice, done: _Push, timings: dict) -> None:
        """The step's record, to every sink; what the next step must know (refused, stale)."""
        v, outcome = choice.pushed, done.outcome
        if outcome == "rejected":  # refused until the next look
            self.refused = self.refused | (np.arange(self.cfg.segments) == v)
        else:
            self.refused = np.zeros_like(self.refused)
        record = step_record(step, v, outcome, done.moved, choice.feasible, choice.scores, choice.command,
                             done.report, self.ep, timings)  # fmt: skip
        record["reasons"] = choice.reasons
        record["arm_refusals"] = choice.refusals
        record["passed_over"] = choice.passed
        record["look_error"] = done.look_error or None
        record["points"] = int(np.asarray(self.obs.cloud.valid).sum()) if outcome == "observed" else None
        if self.truth is not None:
            record["error"] = self._error(self.ep)
        record["world"] = self._world()
        record["object_positions"] = self._positions()
        seen = Frame(step, self.obs, self.ep, choice.command, done.report, v)  # what the pictures draw
        for sink in self.sinks:
            sink.stepped(record, seen if outcome == "observed" else None)
        if outcome == "unknown":
            self.stale = "unknown outcome"

    # ------------------------------------------------------------------------- the link
    def _retry(self, attempt, step: int, logged: bool = True):
        """``attempt()``; where the arm does not answer (a stale stream, a dropped link: not a safety
        refusal) and ``--reconnect-timeout`` allows, waits for the link and attempts once more."""
        try:
            return attempt()
        except RobotError as e:
            if isinstance(e, SafetyViolation) or self.options.reconnect_timeout <= 0:
                raise
            self._wait_for_link(step, e, logged=logged)
            return attempt()

    def _wait_for_link(self, step: int, error: Exception, during: bool = False, logged: bool = True) -> None:
        """Waits at most ``--reconnect-timeout`` s for the arm to answer again: every attempt rebuilds
        the client (``driver.reconnect()``, where the driver is ``Reconnecting``: a new roslibpy
        client, topics and services registered again) and checks the arm's state (connected, a fresh
        joint state, no protective stop); attempts back off from 0.5 s to 8 s. A ``link`` record
        either way (``logged`` False: none, before the log has begun; ``during``: the link was lost
        during step ``step``'s push, else before it), with the arm's state read back when it is
        (joints, protective stop); raises ``NotConnected`` if the arm did not come back."""
        timeout = self.options.reconnect_timeout
        self._note(f"miil live: the arm does not answer ({type(error).__name__}: {error}); waiting up to "
                   f"{timeout:g} s for the link")  # fmt: skip
        t0, delay, attempts, last = time.monotonic(), 0.5, 0, str(error)
        head = {"kind": "link", **({"during_step": step} if during else {"before_step": step}),
                "lost": f"{type(error).__name__}: {error}"}  # fmt: skip
        while True:
            checkpoint(self.robot.cancel)
            attempts += 1
            try:
                if isinstance(self.driver, Reconnecting):
                    self.driver.reconnect()
                state = self.robot.state()
                if state.ok:
                    waited = time.monotonic() - t0
                    self._keep(logged, {**head, "ok": True, "attempts": attempts, "waited_s": waited,
                                        "joints": state.joints,
                                        "protective_stop": state.protective_stop})  # fmt: skip
                    self._note(f"miil live: the link is back after {waited:.1f} s ({attempts} attempts)")
                    return
                last = "protective stop" if state.protective_stop else "no fresh joint state"
            except RobotError as e:
                last = f"{type(e).__name__}: {e}"
            if time.monotonic() - t0 + delay > timeout:
                self._keep(logged, {**head, "ok": False, "attempts": attempts,
                                    "waited_s": time.monotonic() - t0, "last": last})  # fmt: skip
                raise NotConnected(
                    f"the arm did not come back within --reconnect-timeout {timeout:g} s "
                    f"({attempts} attempts; last: {last})"
                )
            time.sleep(delay)
            delay = min(2 * delay, 8.0)

    # ------------------------------------------------------------------------- small parts
    def _keep(self, logged: bool, record: dict) -> None:
        if logged:
            for sink in self.sinks:
                sink.kept(record)

    def _note(self, text: str) -> None:
        for sink in self.sinks:
            sink.note(text)

    def _say_if_sparse(self, obs, seg, which: str) -> None:
        """A note when a look is too sparse to trust (``episode.sparse_look``)."""
        why = episode.sparse_look(self.cfg, obs, seg)
        if why:
            self._note(f"miil live: {which} is too sparse to trust: {why}")

    def _world(self):
        """The simulated world's exact state (a ``WorldSnapshot``), or None for a real arm."""
        return self.driver.world_state() if isinstance(self.driver, WorldSnapshot) else None

    def _positions(self):
        """Where the objects are (a ``GroundTruth``), or None for a real arm."""
        return self.driver.object_positions() if isinstance(self.driver, GroundTruth) else None

    def _error(self, ep) -> float:
        """The average error per edge of ``ep``'s posterior against the first look's truth."""
        g, evaluated = self.truth
        q = planner.posterior(ep.planner)
        return float(model.average_edge_error(q, model.same_object(jnp.asarray(g)), jnp.asarray(evaluated)))


def _arm_refusals(robot, commands, candidates) -> list:
    """Per push: None where it is not a candidate, else ``robot.check``'s answer ("" = it would be
    sent; else the envelope's ``"rule: reason"``)."""
    return [robot.check(c) if ok else None for c, ok in zip(commands, candidates.tolist(), strict=True)]


def passed_over(v, scores, feasible, reasons, refusals, refused) -> list[dict]:
    """The pushes more informative than the chosen ``v`` (expected gain above its), most
    informative first, each with why it was passed over."""
    out = []
    for i in np.argsort(-scores, kind="stable").tolist():
        if scores[i] <= scores[v]:
            break
        if feasible[i]:  # as informative but not drawn (warm-up or success weighting): no reason
            why = "feasible, not chosen (warm-up or success weighting)"
        elif refusals[i]:
            why = f"{reasons[i]}: {refusals[i]}"
        elif refused[i]:
            why = "refused by the controller since the last look"
        else:
            why = reasons[i]
        out.append({"segment": i, "gain": float(scores[i]), "why": why})
    return out


def rebuild(records: list[dict], steps: Steps, cfg: episode.EpisodeConfig) -> episode.Episode:
    """The episode after the last logged record: counts replayed from the pushes learnt from (and
    checked against the logged digests), the segmentation of the last step or fresh observation."""
    like = planner.init(cfg.segments, cfg.learning.start())
    seg0 = records[0]["segmentation"]
    template = Segmentation(*(jnp.asarray(np.asarray(seg0[n])) for n in Segmentation._fields))
    ep = episode.Episode(template, like)
    for r in records[1:]:
        if r["kind"] == "observe":
            ep = ep._replace(segmentation=segmentation_from(r["segmentation"], template))
            continue
        if r["kind"] != "step" or not r["learnt"]:  # a link record, or a push not learnt from
            continue
        seg = segmentation_from(r["segmentation"], template)
        ep = steps.learn(ep, r["pushed"], jnp.asarray(np.asarray(r["moved"], bool)), seg)
        if counts_digest(ep.planner.counts) != r["counts_digest"]:
            raise ValueError(f"--resume: replayed counts differ from the logged ones at step {r['step']}")
    return ep
