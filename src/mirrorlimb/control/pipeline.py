"""The control tick: teleop -> gate -> IK -> retarget -> safety -> physics, synchronous.

:class:`Pipeline` is what the daemon runs at a fixed rate on its control thread and what replay
runs on a simulated clock, so both do exactly the same thing. One :meth:`Pipeline.tick` does:

1. one consistent snapshot of the input hub (newest sample per side and kind, and the hub's
   ingest count, which replay uses to feed the same samples);
2. per arm: teleop intent (deadman, relative motion, fine-tune, closure, events); a stale
   sample (older than ``control.stale_timeout_ms``) counts as no sample: hold;
3. per arm: gate pre-IK layers; one IK call for every arm that needs a solve; gate post-IK
   layers; the executed solution becomes the arm's desired joints;
4. per hand: grasp synergy from the trigger (handle mode) or retargeting gated by the hand gate
   (gesture mode);
5. the move-home chord; then safety: a per-joint velocity limit from the robot definition, and
   non-finite values never reach MuJoCo;
6. physics: ``round(period / physics_dt)`` MuJoCo steps, so simulated time keeps pace with the
   tick clock;
7. when a recorder is attached, the tick's topics (deferred builders: serialised on the
   recorder's thread).

Time comes in as ``t_ns`` (monotonic ns); nothing here reads the clock except to measure how
long the stages took (reported, never used to decide anything).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from mirrorlimb.config import Config
from mirrorlimb.control.gate import NUM_HAND_THETA, ArmGate, GateDecision, HandGate, hand_theta
from mirrorlimb.control.ik import ArmIK, ArmTarget, IkResult
from mirrorlimb.control.records import (
    CommandRecord,
    GateRecord,
    IkRecord,
    InputCommandRecord,
    MetricsRecord,
    StateRecord,
    TargetRecord,
    TaskRecord,
    TransformsRecord,
)
from mirrorlimb.control.retarget import HandMapper, make_retargeter
from mirrorlimb.control.task import TaskMonitor, object_rows
from mirrorlimb.control.teleop import ArmIntent, ArmTeleop, Event, Source
from mirrorlimb.errors import RecordingError, StateError
from mirrorlimb.geometry import F64
from mirrorlimb.inputs.hub import InputHub, Sample, SlotSnapshot, sample_from_json, sample_json
from mirrorlimb.robots import Robot
from mirrorlimb.robots.task import Layout, layout_json, sample_layout
from mirrorlimb.sim.simulation import Sim
from mirrorlimb.wire.hand_topology import WRIST
from mirrorlimb.wire.schema import HandFrame, HandleFrame

STAGES = ("teleop", "gate", "ik", "retarget", "physics", "record")
N_ARM_THETA = 4
#: /tf every this many ticks (at 100 Hz: 50 Hz)
TF_EVERY_TICKS = 2


class RecorderLike(Protocol):
    """What the pipeline needs of a recorder (``record.Recorder`` is one)."""

    @property
    def recording(self) -> bool: ...

    def write(self, topic: str, log_time_ns: int, message: Any) -> bool: ...


@dataclass
class TickInfo:
    """What the last tick did, for status, metrics and tests (buffers reused between ticks)."""

    t_ns: int = 0
    index: int = 0
    ingest_count: int = 0
    stage_ns: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STAGES, 0))
    decisions: dict[str, GateDecision | None] = field(default_factory=dict)
    hand_decisions: dict[str, GateDecision | None] = field(default_factory=dict)
    ik: IkResult | None = None
    events: list[Event] = field(default_factory=list)
    input_to_command_ns: int | None = None
    input_recv_ns: int | None = None  # receive time of the newest fresh sample this tick used
    nonfinite_blocked: int = 0
    engage: dict[str, bool] = field(default_factory=dict)
    reset_seed: int | None = None  # a scene reset applied at the start of this tick
    substep: int = 0  # a step on input arrival: the physics substep its command took effect at
    task_event: str | None = None  # the task monitor's event this tick (lifted, success, ...)


@dataclass
class _Arm:
    side: str
    idx: np.ndarray
    teleop: ArmTeleop
    gate: ArmGate
    seen_handle: int = 0
    seen_hand: int = 0
    wrist_pos: F64 = field(default_factory=lambda: np.zeros(3))
    wrist_quat: F64 = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    fk_q: list[float] = field(default_factory=list)  # arm joints of the last FK
    new_handle: Sample[Any] | None = None  # fresh samples taken in this tick (for recording)
    new_hand: Sample[Any] | None = None


@dataclass
class _Hand:
    side: str
    idx: np.ndarray
    mapper: HandMapper
    gate: HandGate
    theta: F64 = field(default_factory=lambda: np.zeros(NUM_HAND_THETA))
    engaged: bool = False
    closure: float = 0.0


class Pipeline:
    """The control pipeline of one robot; see the module docstring.

    ``sim`` may be passed (e.g. to share a compiled model); otherwise one is built.
    ``on_event`` receives operator events (record start/stop/discard) as they happen.
    """

    def __init__(
        self,
        cfg: Config,
        robot: Robot,
        hub: InputHub,
        *,
        sim: Sim | None = None,
        on_event: Callable[[Event], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.robot = robot
        self.hub = hub
        self.sim = sim if sim is not None else Sim(robot)
        self.on_event = on_event
        self.recorder: RecorderLike | None = None
        self.rate_hz = cfg.control.rate_hz
        self.period_ns = round(1e9 / self.rate_hz)
        self.period_s = self.period_ns / 1e9
        self.n_substeps = max(1, round(self.period_s / robot.physics_dt_s))
        self.stale_ns = int(cfg.control.stale_timeout_ms * 1e6)
        self.ik = ArmIK(robot.pin_model, robot.arms, cfg.ik)
        # operator motion -> robot motion: the config's, or (0) the robot definition's
        self.motion_scale = cfg.teleop.motion_scale or robot.definition.motion_scale
        n = len(robot.joint_names)
        self.q_cmd = robot.q_home_rad.copy()
        self.q_des = robot.q_home_rad.copy()
        self._q_warm = np.empty(n)
        self._q_meas = np.empty(n)
        v_max = np.minimum(robot.v_max_rad_s, cfg.control.max_joint_speed_rad_s)
        self._step_max = v_max * self.period_s
        self._neg_step_max = -self._step_max
        self._step_buf = np.empty(n)
        self._lim_buf = np.empty(n)
        self._home_step = cfg.teleop.home_speed_rad_s * self.period_s
        self.arms: dict[str, _Arm] = {}
        for spec in robot.arms:
            idx = robot.indices(spec.joint_names)
            home_pos, _ = self.ik.fk(self.q_cmd, spec.name)
            self.arms[spec.name] = _Arm(
                spec.name,
                idx,
                ArmTeleop(cfg.teleop, spec.name, home_pos, self.rate_hz, self.motion_scale),
                ArmGate(cfg.gate, N_ARM_THETA, len(idx), self.stale_ns),
            )
        self.hands: dict[str, _Hand] = {}
        for hspec in robot.hands:
            hidx = robot.indices(hspec.joint_names)
            self.hands[hspec.name] = _Hand(
                hspec.name,
                hidx,
                make_retargeter(robot.pin_model, hspec, cfg.retarget),
                HandGate(cfg.gate, NUM_HAND_THETA, len(hidx), self.stale_ns),
            )
        self._snap = SlotSnapshot()
        self._engage_requests: deque[tuple[str, bool]] = deque()
        self._reset_requests: deque[int] = deque()
        self._reachable: dict[str, bool] = {}
        self._targets: dict[str, ArmTarget | None] = {}
        self.info = TickInfo()
        self.input_info = TickInfo()  # what the last step on input arrival did (react)
        self.ticks = 0
        self.input_steps = 0
        # physics runs lazily: substeps of the period the last tick opened already run (None:
        # no period open, before the first tick)
        self._period_done: int | None = None
        self._period_start_ns = 0
        self._substep_ns = max(1, self.period_ns // self.n_substeps)
        self._last_command_ns: int | None = None
        self.sim.reset(self.q_cmd)
        # the scene: objects, the task and its layout (drawn from a seed)
        self._obj_poses = self.sim.object_poses()
        self.task_def = robot.definition.task
        self.task: TaskMonitor | None = None
        self.scene_seed: int | None = None
        self.layout: Layout = {}
        if self.task_def is not None:
            self.task = TaskMonitor(self.task_def, self.sim.object_names)
            self._lay_out(cfg.task.seed)

    # -- state -------------------------------------------------------------------------------

    def request_engage(self, arm: str, engaged: bool) -> None:
        """Engage/disengage an arm from outside (page button, HTTP API); thread-safe.

        Applied at the start of the next tick and recorded with it (``/command/joints``
        ``engage``), so replay applies it at the same tick.
        """
        if arm not in self.arms:
            raise ValueError(f"arm {arm!r}: this robot's arms are {sorted(self.arms)}")
        self._engage_requests.append((arm, bool(engaged)))

    def request_reset(self, seed: int | None = None) -> int:
        """Put the robot home and lay the scene out anew from ``seed`` (default: the next
        one); thread-safe. Applied at the start of the next tick and recorded with it, so
        replay applies it at the same tick. Refused (StateError) while an arm is engaged."""
        engaged = [side for side, on in self.engaged().items() if on]
        if engaged:
            raise StateError(
                f"reset refused: the {' and '.join(engaged)} arm is engaged; release it first"
            )
        if seed is None:
            seed = (self.scene_seed + 1) if self.scene_seed is not None else self.cfg.task.seed
        self.queue_reset(seed)
        return int(seed)

    def queue_reset(self, seed: int) -> None:
        """Queue a reset to ``seed`` for the next tick without the engaged check (replay: the
        recording says it was applied there)."""
        self._reset_requests.append(int(seed))

    def _lay_out(self, seed: int) -> None:
        """Objects to the layout of ``seed``, at rest; the task starts over."""
        self.scene_seed = seed
        if self.task_def is None:
            return
        self.layout = sample_layout(self.task_def, seed)
        self.sim.set_object_poses(self.layout)
        if self.task is not None:
            self.sim.object_poses(self._obj_poses)
            self.task.start(int(self.sim.data.time * 1e9), self._obj_poses, seed)

    def _apply_reset(self, seed: int) -> None:
        self.q_cmd[:] = self.robot.q_home_rad
        self.q_des[:] = self.robot.q_home_rad
        self.sim.reset(self.q_cmd)
        self._reachable.clear()
        self._lay_out(seed)

    def scene_state(self) -> dict[str, Any]:
        """The scene's seed and layout (episode metadata, status)."""
        return {"seed": self.scene_seed, "layout": layout_json(self.layout)}

    def object_state(self) -> dict[str, Any]:
        """Every free object's pose (world = robot frame, quat_xyzw), for status."""
        poses = self.sim.object_poses()
        return {
            n: {
                "position": poses[i, :3].round(5).tolist(),
                "orientation": poses[i, 3:].round(5).tolist(),
            }
            for i, n in enumerate(self.sim.object_names)
        }

    def _obj_poses_now(self) -> F64:
        if self.task is None:  # without a task nothing refreshed the buffer this tick
            self.sim.object_poses(self._obj_poses)
        return self._obj_poses

    def arm_reachable(self, side: str) -> bool:
        """Whether the arm's last IK solve reached its target (1 mm / 1 deg by the IK's own
        tolerances); True while the arm has no target."""
        return self._reachable.get(side, True)

    def engaged(self) -> dict[str, bool]:
        return {side: a.teleop.intent.engaged for side, a in self.arms.items()}

    def hand_closure(self, side: str) -> float:
        """Measured closure 0..1 of a hand: where its joints are between open and closed."""
        h = self.hands.get(side)
        if h is None:
            return 0.0
        q = self.sim.q_rad(self._q_meas)[h.idx]
        lo, hi = h.mapper.open_q_rad, h.mapper.closed_q_rad
        span = hi - lo
        mask = np.abs(span) > 1e-9
        if not np.any(mask):
            return 0.0
        frac = np.clip((q[mask] - lo[mask]) / span[mask], 0.0, 1.0)
        return float(np.mean(frac))

    def initial_state(self) -> dict[str, Any]:
        """What replay needs to start where this pipeline is now (recorded at episode start)."""
        return {
            "q_cmd": self.q_cmd.tolist(),
            "q_des": self.q_des.tolist(),
            **self.sim.state(),
            "ingest_count": self.hub.ingest_count,
            # the open period's physics already run, and when the last command was computed
            # (how far the next one may move the joints)
            "period_substeps_done": self._period_done,
            "period_start_ns": self._period_start_ns,
            "last_command_ns": self._last_command_ns,
            # what each stage carries into the next step (anchors, gate references, the IK's
            # restart memory, the finger retargeter's warm start): replay starts from it, so
            # an episode may open with an arm engaged or just released
            "carry": self.carry_state(),
        }

    def carry_state(self) -> dict[str, Any]:
        """Every stage's state that carries into the next step, as JSON values."""
        return {
            "arms": {
                side: {"teleop": a.teleop.carry_state(), "gate": a.gate.carry_state()}
                for side, a in self.arms.items()
            },
            "hands": {
                side: {
                    "gate": h.gate.carry_state(),
                    "mapper": h.mapper.carry_state(),
                    "theta": h.theta.tolist(),
                }
                for side, h in self.hands.items()
            },
            "ik": self.ik.carry_state(),
            "inputs": self._slots_state(),
        }

    def _slots_state(self) -> dict[str, Any]:
        """The newest sample of each arm's input slots, and whether the arm has seen it: a step
        holds on (and engages from) a sample that came before the episode."""
        snap = SlotSnapshot()
        self.hub.snapshot_slots(snap)
        out: dict[str, Any] = {}
        for kind, slots in (("handle", snap.handle), ("hand", snap.hand)):
            out[kind] = {}
            for side, arm in self.arms.items():
                version, sample = slots.get(side, (0, None))
                seen = arm.seen_handle if kind == "handle" else arm.seen_hand
                out[kind][side] = {
                    "sample": None if sample is None else sample_json(sample),
                    "fresh": version != seen,
                }
        return out

    def _restore_slots(self, state: dict[str, Any]) -> None:
        for kind in ("handle", "hand"):
            slots = self.hub.handle if kind == "handle" else self.hub.hand
            for side, arm in self.arms.items():
                entry = state.get(kind, {}).get(side)
                if entry is None:
                    continue
                raw = entry.get("sample")
                version = slots[side].restore(None if raw is None else sample_from_json(raw))
                seen = version - 1 if entry.get("fresh") else version
                if kind == "handle":
                    arm.seen_handle = seen
                else:
                    arm.seen_hand = seen

    def restore_carry(self, state: dict[str, Any]) -> None:
        """Put back a :meth:`carry_state`; a side it does not name is a RecordingError."""
        arms, hands = state.get("arms", {}), state.get("hands", {})
        for side, a in self.arms.items():
            if side not in arms:
                raise RecordingError(f"initial state: no carried state for the {side} arm")
            a.teleop.restore_carry(arms[side]["teleop"])
            a.gate.restore_carry(arms[side]["gate"])
        for side, h in self.hands.items():
            if side not in hands:
                raise RecordingError(f"initial state: no carried state for the {side} hand")
            h.gate.restore_carry(hands[side]["gate"])
            h.mapper.restore_carry(hands[side]["mapper"])
            h.theta[:] = hands[side]["theta"]
        self.ik.restore_carry(state.get("ik", {}))
        self._restore_slots(state.get("inputs", {}))

    def restore(self, state: dict[str, Any], scene: dict[str, Any] | None = None) -> None:
        """Start from a state :meth:`initial_state` gave (replay of a mid-session episode);
        ``scene`` (:meth:`scene_state`) names its layout, and the task starts over from it."""
        self.q_cmd[:] = state["q_cmd"]
        self.q_des[:] = state["q_des"]
        self.sim.restore(state)
        done = state.get("period_substeps_done")
        self._period_done = None if done is None else int(done)
        self._period_start_ns = int(state.get("period_start_ns", 0))
        last = state.get("last_command_ns")
        self._last_command_ns = None if last is None else int(last)
        carried = state.get("carry")
        if carried is not None:
            self.restore_carry(carried)
        else:  # recorded before the stages' state was (an episode opened released)
            for arm in self.arms.values():
                arm.teleop.restore_last_step(self._last_command_ns)
        if scene is not None:
            self.scene_seed = scene.get("seed")
        poses = self.sim.object_poses(self._obj_poses)
        names = self.sim.object_names
        self.layout = {n: (poses[i, :3].copy(), poses[i, 3:].copy()) for i, n in enumerate(names)}
        if self.task is not None:
            self.task.start(int(self.sim.data.time * 1e9), poses, self.scene_seed)

    # -- the tick ----------------------------------------------------------------------------

    def tick(self, t_ns: int, started_ns: int | None = None) -> TickInfo:
        """Run one control tick at time ``t_ns``; returns the (reused) :class:`TickInfo`.

        In order: the physics of the period the last tick opened (its substeps not yet run by
        :meth:`react`) and the task monitor, so the simulation stands at ``t_ns``; resets and
        engage requests; the control stages on the newest input; a new period opens (its
        physics runs lazily, up to the next input step or tick); the tick's topics.

        ``started_ns`` (same clock) is when the tick really began, if later than scheduled;
        it only feeds the input-to-command latency metric, never a decision.
        """
        info = self.info
        self._begin(info, t_ns)
        info.reset_seed = None
        info.task_event = None
        stage = info.stage_ns
        t0 = time.perf_counter_ns()
        if self._period_done is not None:
            self._advance(self.n_substeps)
            if self.task is not None:
                self.sim.object_poses(self._obj_poses)
                info.task_event = self.task.step(
                    int(self.sim.data.time * 1e9), self._obj_poses, self.sim.object_speeds()
                )
        t1 = time.perf_counter_ns()
        stage["physics"] = t1 - t0
        while self._reset_requests:
            seed = self._reset_requests.popleft()
            self._apply_reset(seed)
            info.reset_seed = seed
        while self._engage_requests:
            arm_name, on = self._engage_requests.popleft()
            self.arms[arm_name].teleop.request_engage(on)
            info.engage[arm_name] = on
        t2 = time.perf_counter_ns()
        self.hub.snapshot_slots(self._snap)
        self._control(info, t_ns, t_ns if started_ns is None else started_ns, t2)
        self._period_done = 0
        self._period_start_ns = t_ns
        t7 = time.perf_counter_ns()
        # 6. recording
        rec = self.recorder
        if rec is not None and rec.recording:
            self._record(rec, t_ns, info)
        stage["record"] = time.perf_counter_ns() - t7
        self._emit_events(info)
        self.ticks += 1
        return info

    def react(
        self,
        t_ns: int,
        started_ns: int | None = None,
        *,
        substep: int | None = None,
        force: bool = False,
    ) -> TickInfo | None:
        """A control step on input arrival, between ticks (the control loop calls it when the
        hub takes in a sample): the physics of the open period up to the substep ``t_ns``
        falls in, then the control stages on the newest input; the command takes effect from
        that substep. Returns the (reused) :attr:`input_info`, or None when nothing was done:
        no period is open, ``t_ns`` is past the period (the tick is due and takes the input),
        or no arm has a fresh sample (unless ``force``). Replay passes the recorded
        ``substep`` and ``force``.

        Each step is recorded (``/command/input``: the command, the substep it took effect at,
        the ingest count it saw), with the input it took in, its gate decisions, targets and
        IK, so replay reproduces it exactly.
        """
        if self._period_done is None:
            return None
        if substep is None:
            substep = max(0, (t_ns - self._period_start_ns) // self._substep_ns)
            if substep >= self.n_substeps:
                return None
        snap = self._snap
        self.hub.snapshot_slots(snap)
        if not force and not self._any_fresh(snap):
            return None
        info = self.input_info
        self._begin(info, t_ns)
        t0 = time.perf_counter_ns()
        self._advance(max(int(substep), self._period_done))
        t1 = time.perf_counter_ns()
        info.stage_ns["physics"] = t1 - t0
        info.substep = self._period_done
        self._control(info, t_ns, t_ns if started_ns is None else started_ns, t1)
        t7 = time.perf_counter_ns()
        rec = self.recorder
        if rec is not None and rec.recording:
            self._record_input_step(rec, t_ns, info)
        info.stage_ns["record"] = time.perf_counter_ns() - t7
        self._emit_events(info)
        self.input_steps += 1
        return info

    def finish_period(self) -> None:
        """Run the open period's remaining physics now (offline users that read the
        simulation right after a tick: it then stands one period on, as the next tick would
        leave it); the next tick then runs none."""
        if self._period_done is not None:
            self._advance(self.n_substeps)

    def _begin(self, info: TickInfo, t_ns: int) -> None:
        info.t_ns = t_ns
        info.index = self.ticks
        info.events.clear()
        info.ik = None
        info.input_to_command_ns = None
        info.input_recv_ns = None
        info.engage.clear()

    def _advance(self, substep: int) -> None:
        """Physics of the open period up to ``substep`` (of ``n_substeps``)."""
        done = self._period_done
        if done is None or substep <= done:
            return
        self.sim.step(substep - done)
        self._period_done = substep

    def _any_fresh(self, snap: SlotSnapshot) -> bool:
        """Whether some arm has a sample it has not taken yet."""
        for side, arm in self.arms.items():
            h = snap.handle.get(side)
            if h is not None and h[0] != arm.seen_handle and h[1] is not None:
                return True
            g = snap.hand.get(side)
            if g is not None and g[0] != arm.seen_hand and g[1] is not None:
                return True
        return False

    def _emit_events(self, info: TickInfo) -> None:
        if self.on_event is not None:
            for ev in info.events:
                self.on_event(ev)

    def _control(self, info: TickInfo, t_ns: int, started_ns: int, t0: int) -> None:
        """Teleop -> gate -> IK -> retarget -> safety -> the actuator command, on the hub
        snapshot just taken (``t0``: perf counter when the step began)."""
        stage = info.stage_ns
        snap = self._snap
        info.ingest_count = snap.ingest_count
        newest_recv: int | None = None

        # 1. teleop
        for side, arm in self.arms.items():
            arm.new_handle = arm.new_hand = None
            handle, handle_fresh = self._take(snap.handle.get(side), arm, "handle", t_ns)
            hand, hand_fresh = self._take(snap.hand.get(side), arm, "hand", t_ns)
            if not arm.teleop.intent.engaged:  # the wrist pose is only read to engage
                self._wrist_fk(arm)
            intent = arm.teleop.step(
                t_ns, handle, hand, handle_fresh, hand_fresh, arm.wrist_pos, arm.wrist_quat
            )
            if intent.events:
                info.events.extend(intent.events)
            if intent.fresh:
                recv = self._recv_ns(snap, side, intent.source)
                if recv is not None and (newest_recv is None or recv > newest_recv):
                    newest_recv = recv
        t1 = time.perf_counter_ns()
        stage["teleop"] = t1 - t0

        # 2. gate, pre-IK
        targets = self._targets
        targets.clear()
        q_warm = self._q_warm
        q_warm[:] = self.q_cmd
        for side, arm in self.arms.items():
            intent = arm.teleop.intent
            info.decisions[side] = None
            if intent.engaged_changed and intent.engaged:
                arm.gate.reset(
                    intent.target_pos_m, intent.target_quat_xyzw, intent.theta, self.q_des[arm.idx]
                )
            if not intent.engaged:
                continue
            if intent.fresh and intent.has_target:
                pre = arm.gate.pre(t_ns, intent.target_pos_m, intent.target_quat_xyzw, intent.theta)
                if pre.solve:
                    targets[side] = ArmTarget(pre.target_pos_m, pre.target_quat_xyzw)
                    q_warm[arm.idx] = pre.q_warm
                else:
                    info.decisions[side] = pre.decision
            else:
                info.decisions[side] = arm.gate.tick_without_input(t_ns)
        t2 = time.perf_counter_ns()

        # 3. IK for every arm that asked, then gate post-IK
        if targets:
            result = self.ik.solve(q_warm, targets)
            info.ik = result
            t3 = time.perf_counter_ns()
            for side in targets:
                arm = self.arms[side]
                self._reachable[side] = result.arms[side].converged
                decision = arm.gate.post(t_ns, result.q_rad[arm.idx])
                info.decisions[side] = decision
                if decision.execute:
                    self.q_des[arm.idx] = decision.phi
            t4 = time.perf_counter_ns()
            stage["ik"] = t3 - t2
            stage["gate"] = (t2 - t1) + (t4 - t3)
        else:
            t4 = time.perf_counter_ns()
            stage["ik"] = 0
            stage["gate"] = t4 - t1

        # 4. hands
        for side, h in self.hands.items():
            info.hand_decisions[side] = None
            owner = self.arms.get(side)
            if owner is not None:
                self._step_hand(t_ns, h, owner.teleop.intent, info)

        # 5. move home, safety: how far joints may move is the time since the last command
        # (a whole period, or less after a step on input arrival)
        last = self._last_command_ns
        self._last_command_ns = t_ns
        full = last is None or t_ns - last >= self.period_ns
        frac = 1.0 if full else max(0, t_ns - last) / self.period_ns  # type: ignore[operator]
        for arm in self.arms.values():
            if arm.teleop.intent.home and not arm.teleop.intent.engaged:
                d = self.robot.q_home_rad[arm.idx] - self.q_des[arm.idx]
                home_step = self._home_step if full else self._home_step * frac
                self.q_des[arm.idx] += np.clip(d, -home_step, home_step)
        self._apply_command(info, full, frac)
        t6 = time.perf_counter_ns()
        if newest_recv is not None:
            # receive -> command applied, on the input's clock: when the step really started
            # (the control loop passes it; replay runs on the scheduled time) plus its work
            info.input_to_command_ns = started_ns + (t6 - t0) - newest_recv
            info.input_recv_ns = newest_recv
        # the command application is part of "gate" safety work; count it with retarget
        stage["retarget"] = t6 - t4

    def _wrist_fk(self, arm: _Arm) -> None:
        """The commanded wrist pose (FK of ``q_cmd``), where an engage anchors the target;
        recomputed only when the arm moved."""
        q_arm = self.q_cmd[arm.idx].tolist()
        if q_arm != arm.fk_q:  # lists: NaN never equal, as np.array_equal
            arm.wrist_pos, arm.wrist_quat = self.ik.fk(self.q_cmd, arm.side)
            arm.fk_q = q_arm

    def _take(
        self, entry: tuple[int, Sample[Any] | None] | None, arm: _Arm, kind: str, t_ns: int
    ) -> tuple[Any, bool]:
        """(frame or None if missing/stale, fresh since last tick)."""
        if entry is None:
            return None, False
        version, sample = entry
        seen = arm.seen_handle if kind == "handle" else arm.seen_hand
        fresh = version != seen
        if kind == "handle":
            arm.seen_handle = version
        else:
            arm.seen_hand = version
        if sample is None or t_ns - sample.recv_ns > self.stale_ns:
            return None, False
        if fresh:  # recorded as /input/handle or /input/hand by this tick
            if kind == "handle":
                arm.new_handle = sample
            else:
                arm.new_hand = sample
        return sample.frame, fresh

    @staticmethod
    def _recv_ns(snap: SlotSnapshot, side: str, source: Source) -> int | None:
        entry = snap.handle.get(side) if source is Source.HANDLE else snap.hand.get(side)
        if entry is None or entry[1] is None:
            return None
        return entry[1].recv_ns

    def _step_hand(self, t_ns: int, h: _Hand, intent: ArmIntent, info: TickInfo) -> None:
        mapper = h.mapper
        if intent.engaged_changed and intent.engaged:
            h.gate.reset(h.theta, self.q_des[h.idx])
        if not intent.engaged:
            return
        if intent.source is Source.HANDLE:
            # trigger -> grasp synergy / gripper width; a scalar needs no jump filter beyond
            # the joint velocity limit
            self.q_des[h.idx] = mapper.closure(intent.closure)
            return
        joints = intent.hand_joints_m
        quats = intent.hand_quats_xyzw
        if intent.source is not Source.HAND or joints is None or quats is None:
            info.hand_decisions[h.side] = h.gate.tick_without_input(t_ns)
            return
        if not intent.fresh:
            info.hand_decisions[h.side] = h.gate.tick_without_input(t_ns)
            return
        hand_theta(joints, quats[WRIST], out=h.theta)
        pre = h.gate.pre(t_ns, h.theta)
        if not pre.solve:
            info.hand_decisions[h.side] = pre.decision
            return
        q = mapper.retarget(joints, quats, self.q_des[h.idx])
        decision = h.gate.post(t_ns, q)
        info.hand_decisions[h.side] = decision
        if decision.execute:
            self.q_des[h.idx] = decision.phi

    def _apply_command(self, info: TickInfo, full: bool = True, frac: float = 1.0) -> None:
        """Velocity-limit ``q_des`` into ``q_cmd`` (``frac`` of a period's travel unless
        ``full``); never let a non-finite value through."""
        # a finite sum means every value is finite; otherwise look closely
        if not math.isfinite(float(self.q_des.sum())) and not np.all(np.isfinite(self.q_des)):
            bad = ~np.isfinite(self.q_des)
            self.q_des[bad] = self.q_cmd[bad]
            info.nonfinite_blocked += 1
        step = self._step_buf
        np.subtract(self.q_des, self.q_cmd, out=step)
        if full:
            np.clip(step, self._neg_step_max, self._step_max, out=step)
        else:
            lim = self._lim_buf
            np.multiply(self._step_max, frac, out=lim)
            np.minimum(step, lim, out=step)
            np.negative(lim, out=lim)
            np.maximum(step, lim, out=step)
        self.q_cmd += step
        np.clip(self.q_cmd, self.robot.q_lower_rad, self.robot.q_upper_rad, out=self.q_cmd)
        self.sim.set_command(self.q_cmd)

    # -- recording ---------------------------------------------------------------------------

    def _record_input_step(self, rec: RecorderLike, t_ns: int, info: TickInfo) -> None:
        """A step on input arrival: what the control stages took in and decided, the command
        with the substep it took effect at, and its timings."""
        self._record_control(rec, t_ns, info)
        rec.write(
            "/command/input",
            t_ns,
            InputCommandRecord(
                self.q_cmd.copy(), info.index, info.substep, info.ingest_count, self.n_substeps
            ),
        )
        rec.write(
            "/metrics",
            t_ns,
            MetricsRecord(
                sum(info.stage_ns.values()),
                info.input_to_command_ns,
                dict(info.stage_ns),
                "input",
            ),
        )

    def _record(self, rec: RecorderLike, t_ns: int, info: TickInfo) -> None:
        """The tick's topics as typed records (copies; serialised on the writer thread)."""
        self._record_control(rec, t_ns, info)
        self._record_tick(rec, t_ns, info)

    def _record_control(self, rec: RecorderLike, t_ns: int, info: TickInfo) -> None:
        """The control stages' topics: input taken in, gate decisions, targets, IK."""
        for arm in self.arms.values():
            # the normalised input this tick took in (robot frame, paper schema)
            sh, sn = arm.new_handle, arm.new_hand
            if sh is not None:
                rec.write("/input/handle", t_ns, HandleFrame(sh.timestamp_ms, (sh.frame,), sh.seq))
            if sn is not None:
                rec.write("/input/hand", t_ns, HandFrame(sn.timestamp_ms, (sn.frame,), sn.seq))
        for side, d in info.decisions.items():
            if d is not None:
                rec.write("/gate", t_ns, GateRecord(side, d))
        for side, d in info.hand_decisions.items():
            if d is not None:
                rec.write("/gate", t_ns, GateRecord(side + "_hand", d))
        for side, arm in self.arms.items():
            it = arm.teleop.intent
            if it.engaged and it.has_target:
                rec.write(
                    "/target/" + side,
                    t_ns,
                    TargetRecord(t_ns, it.target_pos_m.copy(), it.target_quat_xyzw.copy()),
                )
        if info.ik is not None:
            rec.write("/ik", t_ns, IkRecord(info.ik))

    def _record_tick(self, rec: RecorderLike, t_ns: int, info: TickInfo) -> None:
        rec.write(
            "/command/joints",
            t_ns,
            CommandRecord(
                self.q_cmd.copy(),
                info.index,
                info.ingest_count,
                self.robot.joint_names if info.index == 0 else None,
                dict(info.engage) if info.engage else None,
                info.reset_seed,
            ),
        )
        q = self.sim.q_rad(self._q_meas)
        rec.write("/state/joints", t_ns, StateRecord(q.copy(), self.sim.qd_rad_s()))
        if info.index % TF_EVERY_TICKS == 0:  # 50 Hz at 100 Hz: wrists and every free object
            rows = tuple(("world", f"{side}_wrist", *self.sim.ee_pose(side)) for side in self.arms)
            rows += object_rows(self.sim.object_names, self._obj_poses_now())
            rec.write("/tf", t_ns, TransformsRecord(t_ns, rows))
        if self.task is not None and (info.task_event is not None or info.reset_seed is not None):
            rec.write(
                "/task",
                t_ns,
                TaskRecord(
                    "reset" if info.task_event is None else info.task_event,
                    self.task.outcome(),
                    self.scene_state() if info.reset_seed is not None else None,
                ),
            )
        rec.write(
            "/metrics",
            t_ns,
            MetricsRecord(
                sum(info.stage_ns.values()), info.input_to_command_ns, dict(info.stage_ns)
            ),
        )
