"""The plan: stances alternating the support foot, each a transfer, a lift, a chain of excitation phases and a
lowering, designed in sequence and refined; its checks and what it is predicted to determine.
"""

from __future__ import annotations

import copy
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from typing import Callable

import numpy as np

from .. import inverse_kinematics, memory
from .. import simulate as sim_mod
from ..errors import InputError, option
from ..estimation import design, identify, kernel_cache, residual
from ..estimation.design import Design
from ..estimation.pipeline import prepare_logs
from ..geometry.robot import Robot
from ..walking import motion as motion_mod
from ..walking.motion import Motion
from . import parallel
from .constraints import compiled_constraints, constraint_functions, kernel_functions
from .excitation import ExciteReport, add_segment, excite, next_posture, walk_sensitivity
from .options import MIN_EXCITE_S, SAMPLED_MARGIN, PlanOptions
from .postures import Stance, footprints, lift, posture_pool, slowed, stance_postures, transfer

__all__ = ['SIDES', 'DesignedPhase', 'Layout', 'PlanHistory', 'PlanSummary', 'Plan', 'check_robot', 'plan',
           'build_kernels_ahead', 'laid_out', 'planned', 'DraftState', 'drafted', 'refined', 'best_refinement', 'assembled',
           'candidate_block', 'scheduled_options', 'design_history', 'plan_summary', 'options_json', 'predicted',
           'describe']


#: The support sides, in the order a plan's stances take them (its first stance stands on the left foot).
SIDES = ("left", "right")


@dataclass(frozen=True, eq=False)
class DesignedPhase:
    """An excitation phase of the plan: its stance (the ``stance_k``-th of the plan) and place in it (``e``), its
    ends and joint trajectory, the information it adds and how it was found."""

    stance_k: int
    e: int
    stance: Stance
    q_from: np.ndarray
    q_to: np.ndarray
    q: np.ndarray
    F: np.ndarray
    report: ExciteReport


@dataclass(frozen=True, eq=False)
class Layout:
    """A plan before its excitation phases: the options as scheduled (:func:`scheduled_options`), each side's
    stance postures, its lift and lowering (the same in each of its stances) and their information, the neutral
    posture the plan starts and ends in, the support side of each stance, the phases in a stance, and the design
    (``dsg``) whose information is that of every lift and lowering of the plan."""

    opts: PlanOptions
    stances: dict
    lifts: dict
    F_lifts: dict
    neutral: np.ndarray
    T_neutral: np.ndarray
    feet: dict
    sides: tuple[str, ...]
    n_excite: int
    dsg: Design


@dataclass(frozen=True)
class PlanHistory:
    """The predicted RMS errors (mm) of the calibrated model after each point of the plan (``time_s``): on random
    configurations and on a walk's frame pairs."""

    time_s: list[float]
    random_rms_mm: list[float]
    walk_rms_mm: list[float]

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class PlanSummary:
    """What a plan is: the robot, its duration and rate, its excitation phases, the criterion, the design's noise
    and prior, the checks of the written motion (:func:`poecal.walking.motion.check`), the options."""

    robot: dict
    duration_s: float
    rate_hz: float
    phases: tuple[ExciteReport, ...]
    criterion: str
    design: dict
    checks: dict
    options: PlanOptions
    plan_time_s: float

    def to_json(self) -> dict:
        return {"kind": "plan", "robot": self.robot, "duration_s": self.duration_s, "rate_hz": self.rate_hz,
                "phases": [r.to_json() for r in self.phases], "criterion": self.criterion, "design": self.design,
                "checks": self.checks, "options": options_json(self.options), "plan_time_s": self.plan_time_s}


@dataclass(frozen=True, eq=False)
class Plan:
    motion: Motion
    summary: PlanSummary
    history: PlanHistory


def check_robot(robot: Robot, options: PlanOptions) -> None:
    """One-line errors for a robot the planner cannot plan for as given, before any work: a chain joint without
    a range (a plan would assume +-pi, far beyond a real hip or knee), a range the limit margin leaves empty,
    or a camera on a leg (the planner moves the legs under a camera it assumes on the upper body), or a mimic
    joint (the planner moves every chain joint on its own)."""
    names = tuple(dict.fromkeys(j for c in robot.model.chains.values() for j in c.joint_names))
    lim = robot.limits(names)
    where = robot.spec.urdf
    robot.check_no_mimic(names, "the planner moves every chain joint on its own and cannot plan for it; "
                                "calibrate from a walk")
    missing = [j for j, (lo, hi) in zip(names, lim) if not (np.isfinite(lo) and np.isfinite(hi))]
    if missing:
        raise InputError(f"{where}: joint {missing[0]!r}{f' (and {len(missing) - 1} more)' if len(missing) > 1 else ''}"
                         " has no <limit lower upper>; a plan keeps every joint inside its range, so give the "
                         "robot's real limits in the URDF")
    margin = SAMPLED_MARGIN * options.limit_margin_rad
    narrow = [(j, hi - lo) for j, (lo, hi) in zip(names, lim) if hi - lo <= 2 * margin]
    if narrow:
        j, width = narrow[0]
        raise InputError(f"{where}: joint {j!r} has a range of {width:.3g}, which the limit margin "
                         f"({options.limit_margin_rad:g} rad, {SAMPLED_MARGIN:g}x at the pool's postures) leaves "
                         "empty: give a smaller --limit-margin")
    for side, other in (("left", "right"), ("right", "left")):
        chain = set(robot.model.chains[side].joint_names)
        own, foreign = set(robot.legs.chains[side].joint_names), set(robot.legs.chains[other].joint_names)
        if not own <= chain or chain & foreign:
            raise InputError(f"{where}: the camera link {robot.spec.camera!r} is on a leg (the {side} sole -> camera "
                             "chain does not run through the pelvis); a plan moves the legs under a camera on the "
                             "upper body: give the head camera's link as --camera")


def plan(robot: Robot, options: PlanOptions = PlanOptions(), progress: Callable[[str], None] | None = None,
         workers: int | None = None) -> Plan:
    """The motion of the module docstring for ``robot``, its checks and what it is predicted to determine.
    ``workers``: the processes that find the two support sides' phases at once (:mod:`poecal.planning.parallel`;
    default 2 where this process may run on 2 cores); the plan is the same with any number."""
    say = progress or (lambda _m: None)
    t0 = time.perf_counter()
    if workers is None:
        workers = min(len(SIDES), parallel.available_workers())
    elif isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise InputError(f"{option('workers')} is {workers!r}; give 1 or more processes")
    check_robot(robot, options)
    memory.keep_heap_top()  # MUMPS's workspace, freed and asked for again at every factorisation (poecal.memory)
    w = residual.weights(*options.noise)
    symbolic = {s: constraint_functions(robot, s, options, compile=False) for s in SIDES}
    background = ThreadPoolExecutor(max_workers=max(1, min(os.cpu_count() or 1, 2)))
    try:
        build_kernels_ahead(robot, symbolic, w, background)
        lay = laid_out(robot, options, say, w)  # (while the kernels compile)
    finally:  # the kernels built (a failed plan does not wait for those it will not use), no thread left to fork
        background.shutdown(wait=True, cancel_futures=True)
    cons = {s: compiled_constraints(symbolic[s]) for s in SIDES}
    return planned(robot, lay, cons, say, t0, int(workers))


def build_kernels_ahead(robot: Robot, symbolic: dict, w: np.ndarray, pool: ThreadPoolExecutor) -> None:
    """Start compiling, on ``pool`` and in the order :func:`plan` needs them, the kernels a plan runs that the
    cache does not have: both legs' inverse kinematics, then per support side (the first planned first) its
    objective's pair Jacobians and the four functions of its constraints ``symbolic[side]``
    (:func:`constraint_functions`). Their C code is generated here, in the calling thread (CasADi's symbolic
    objects are not thread-safe: :func:`poecal.estimation.kernel_cache.compile_ahead`); the compilers run on the
    pool's threads while the postures are found and the first stance is planned (IPOPT leaves a core free): a
    TALOS plan's first run waited 23 s for its kernels one after the other. The planner's own calls wait for a
    kernel being compiled and load it; a cached kernel just loads; a build that fails here is left to them to
    report."""
    wt = tuple(float(x) for x in w)
    for side in ("left", "right"):
        kernel_cache.compile_ahead(inverse_kinematics.ik_kernel(robot.legs.chains[side]), pool)
    for side in ("left", "right"):
        kernel_cache.compile_ahead(design.jacobian_kernel(robot.model.chains[side], wt), pool)
        for f in reversed(kernel_functions(symbolic[side])):  # the longest builds (the Jacobians) first
            kernel_cache.compile_ahead(kernel_cache.function_kernel(f), pool)


def laid_out(robot: Robot, options: PlanOptions, say: Callable[[str], None], w: np.ndarray) -> Layout:
    """The plan's :class:`Layout`: its stance postures, schedule, lifts and design (``w``: the design's
    whitening, :func:`poecal.estimation.residual.weights` of the options' noise)."""
    stances, neutral, feet = stance_postures(robot, options)
    limits = {k: robot.limits(c.joint_names) for k, c in robot.model.chains.items()}
    S = design.random_sensitivity(robot.model, limits, n=200, seed=options.seed)
    prior_var = design.prior_variance(robot.model.param_names, options.prior[0], options.prior[1])
    dsg = Design(S, prior_var, w, np.zeros((robot.model.n_params,) * 2), walk_sensitivity(robot, options.seed),
                 options.walk_weight)
    T_neutral = np.eye(4)
    T_neutral[2, 3] = options.crouch * footprints(robot)[1]
    opts, n_stances, n_excite = scheduled_options(robot, stances, neutral, feet, T_neutral, options, say)
    say(f"{n_stances} stances alternating the support foot, each {n_excite} excitation phase(s) of "
        f"{opts.excite_s:.1f} s; nominal model: predicted random-configuration error {dsg.error_m() * 1e3:.1f} mm "
        "(RMS)")
    sides = tuple(SIDES[k % 2] for k in range(n_stances))
    lifts = {side: (lift(robot, feet, stances[side], opts), lift(robot, feet, stances[side], opts, down=True))
             for side in SIDES}
    F_lifts = {}
    for side in SIDES:
        F_lifts[side] = []
        for q in lifts[side]:
            part = replace(dsg, F=np.zeros_like(dsg.F))
            add_segment(part, robot, q, side, opts)
            F_lifts[side].append(part.F)
    for side in SIDES:  # (one lift or lowering at a time, side by side: a fixed order of the floating-point sum)
        for _ in range(sides.count(side)):
            for F in F_lifts[side]:
                dsg.F = dsg.F + F
    return Layout(opts, stances, lifts, F_lifts, neutral, T_neutral, feet, sides, n_excite, dsg)


def planned(robot: Robot, lay: Layout, cons: dict, say: Callable[[str], None], t0: float, workers: int) -> Plan:
    """:func:`plan` once its kernels are built (``cons``: each side's compiled constraints): the stances drafted
    in rounds of one per side (:func:`drafted`), then refined (:func:`refined`), the two sides at once on
    ``workers`` processes; the motion, its history and summary."""
    opts = lay.opts
    phases: list[DesignedPhase] = []
    states: dict[str, DraftState] = {
        side: DraftState(np.random.default_rng([opts.seed, SIDES.index(side)]), None, 0) for side in SIDES}
    for r in range(math.ceil(len(lay.sides) / len(SIDES))):
        round_sides = tuple(s for k, s in enumerate(lay.sides) if k // len(SIDES) == r)
        known = list(phases)
        drafts = parallel.by_key(lambda side, tell: drafted(robot, lay, cons, side, r, known, states[side], tell),
                                 round_sides, workers, say)
        for side, (found, states[side]) in drafts.items():
            phases += found
    phases.sort(key=lambda ph: (ph.stance_k, ph.e))
    dsg = replace(lay.dsg, F=lay.dsg.F + sum(ph.F for ph in phases))
    say(f"both feet's phases: predicted random-configuration error {dsg.error_m() * 1e3:.2f} mm (criterion "
        f"{dsg.criterion():.4e})")
    for r in range(opts.refine_passes):
        new = parallel.by_key(lambda side, tell: refined(robot, lay, cons, phases, side, r, tell), SIDES, workers,
                              say)
        phases, dsg, which = best_refinement(lay, phases, new)
        say(f"refinement {r + 1}/{opts.refine_passes}: predicted random-configuration error "
            f"{dsg.error_m() * 1e3:.2f} mm (criterion {dsg.criterion():.4e}), {which}")
    segments, times, increments = assembled(robot, lay, phases)
    history = design_history(dsg, times, increments)
    q = np.vstack([s[0] for s in segments])
    support = np.concatenate([np.full(s[0].shape[0], s[1]) for s in segments])
    motion = Motion(np.arange(q.shape[0]) / opts.rate_hz, robot.joint_names, q, support)
    return Plan(motion, plan_summary(robot, motion, [ph.report for ph in phases], opts, t0), history)


@dataclass(frozen=True, eq=False)
class DraftState:
    """What a side's drafting carries from one round to its next: its random stream, its posture pool (None
    until its first destination) and how many of the pool's blocks its destinations have tried."""

    rng: np.random.Generator
    pool: np.ndarray | None
    tried: int


def drafted(robot: Robot, lay: Layout, cons: dict, side: str, r: int, known: list[DesignedPhase],
            state: DraftState, say: Callable[[str], None]) -> tuple[list[DesignedPhase], DraftState]:
    """The excitation phases of ``side``'s stance in round ``r`` (the plan's stances taken a pair at a time, one
    per side), each found knowing every lift and lowering of the plan, the phases of the rounds before
    (``known``) and this stance's phases before it (the other side's stance of the round is found at the same
    time; the refinement knows them all); with ``refine_passes``, at ``draft_iterations``: a phase is judged
    again knowing the rest. The phases, and the state the side's next round starts from."""
    opts, st, n = lay.opts, lay.stances[side], lay.n_excite
    rng, pool, tried = copy.deepcopy(state.rng), state.pool, state.tried  # (the caller's state stays as it was)
    own = replace(lay.dsg, F=lay.dsg.F + sum(ph.F for ph in known))
    k = next(k for k, s in enumerate(lay.sides) if s == side and k // len(SIDES) == r)
    draft = opts.draft_iterations if opts.refine_passes else None
    phases, here = [], st.up
    for e in range(n):
        target = st.up
        if e < n - 1:
            if pool is None:  # each destination chosen from its own fresh candidates: the pool holds what the
                # phases try (TALOS's 60 s plan: 120 postures), not options.pool, which at 0.04 % of draws
                # accepted took 11 % of the plan's time
                pool = posture_pool(robot, st, opts, cons[side], rng,
                                    min(opts.pool, opts.candidates * (n - 1) * lay.sides.count(side)))
            target = next_posture(robot, st, own, opts, rng, cons[side], here,
                                  candidate_block(pool, tried, opts.candidates))
            tried += 1
        F_before = own.F.copy()
        q_ex, rep = excite(robot, st, own, opts, rng, cons[side], here, target, max_iterations=draft)
        add_segment(own, robot, q_ex, side, opts)
        phases.append(DesignedPhase(k, e, st, here, target, q_ex, own.F - F_before, rep))
        here = target
        say(f"stance {k + 1}/{len(lay.sides)} ({side} support), phase {e + 1}/{n}: {rep.ipopt} after "
            f"{rep.iterations} iterations; predicted random-configuration error {own.error_m() * 1e3:.2f} mm "
            "with the phases known so far")
    return phases, DraftState(rng, pool, tried)


def candidate_block(pool: np.ndarray, j: int, candidates: int) -> np.ndarray:
    """The postures a side's ``j``-th destination is chosen from: the ``j``-th block of ``candidates`` of its
    pool, or the whole pool where the pool (short of feasible postures) has no such block."""
    block = pool[j * candidates:(j + 1) * candidates]
    return block if block.shape[0] == candidates else pool


def scheduled_options(robot: Robot, stances: dict, neutral: np.ndarray, feet: dict, T_neutral: np.ndarray,
                      options: PlanOptions, say) -> tuple[PlanOptions, int, int]:
    """The options with the transfers and lifts slowed where the speed and balance bounds need it and the
    excitation phases' length that fills the duration; the number of stances and of phases per stance."""
    # the transfers and lifts slowed where the speed bounds need it, so that the schedule is known up front
    lift_s, transfer_s = options.lift_s, options.transfer_s
    for side, other in (("left", "right"), ("right", "left")):
        st, so = stances[side], stances[other]
        lift_s = slowed(robot, lambda T: lift(robot, feet, st, replace(options, lift_s=T)), lift_s, side, options)
        transfer_s = slowed(robot, lambda T: transfer(robot, feet, so.down, st.down, so.T_world_pelvis,
                                                      st.T_world_pelvis, T, options.rate_hz),
                            transfer_s, "double", options)
        transfer_s = 2 * slowed(robot, lambda T: transfer(robot, feet, neutral, st.down, T_neutral, st.T_world_pelvis,
                                                          T, options.rate_hz), transfer_s / 2, "double", options)
    options = replace(options, lift_s=lift_s, transfer_s=transfer_s)
    capped = {j: v for j, v in zip(robot.joint_names, robot.velocity_limits()) if v < options.velocity_rad_s}
    if capped:  # a plausible URDF in the wrong unit shows here, before the plan is slow for no visible reason
        say("speed bounds from the URDF's <limit velocity>, below --velocity "
            f"{options.velocity_rad_s:g}: " + ", ".join(f"{j} {v:g}" for j, v in capped.items()))
    say(f"transfers of {transfer_s:.1f} s, lifts of {lift_s:.1f} s (the speed and balance bounds)")
    # stances of about stance_s, at least one per foot, filling the duration (a stance costs one transfer and two
    # lifts, which the support chains cannot see: few stances, each holding several excitation phases)
    overhead = options.transfer_s + 2 * options.lift_s
    n_stances = max(2, int(round(options.duration_s / options.stance_s)))
    per_stance = options.duration_s / n_stances - overhead
    n_excite = max(1, int(round(per_stance / options.excite_s)))
    excite_s = per_stance / n_excite
    if excite_s < MIN_EXCITE_S:
        raise InputError(f"a plan of {options.duration_s:g} s cannot hold an excitation phase of "
                         f"{MIN_EXCITE_S:g} s on each foot: the transfers ({options.transfer_s:.1f} s) and lifts "
                         f"({options.lift_s:.1f} s) the speed and balance bounds need take "
                         f"{2 * overhead:.1f} s; give --duration {math.ceil(2 * (overhead + MIN_EXCITE_S)):d} or more")
    return replace(options, excite_s=excite_s), n_stances, n_excite


def refined(robot: Robot, lay: Layout, cons: dict, phases: list[DesignedPhase], side: str, r: int,
            say: Callable[[str], None]) -> list[DesignedPhase]:
    """Refinement pass ``r`` of ``side``'s phases: each re-optimised in turn knowing all the others (the other
    side's as the pass found them; same ends, so the motion stays C2), from its own coefficients, and kept only
    where the plan's criterion drops; the side's phases, replaced or kept."""
    opts = lay.opts
    rng = np.random.default_rng([opts.seed, SIDES.index(side), r + 1])
    now = replace(lay.dsg, F=lay.dsg.F + sum(ph.F for ph in phases))
    mine = [ph for ph in phases if ph.stance.side == side]
    out = []
    for i, ph in enumerate(mine):
        rest = now.F - ph.F
        trial = replace(now, F=rest.copy())
        q_ex, rep = excite(robot, ph.stance, trial, opts, rng, cons[side], ph.q_from, ph.q_to,
                           start=ph.report.coefficients)
        add_segment(trial, robot, q_ex, side, opts)
        kept = trial.criterion() < now.criterion()
        if kept:
            ph = replace(ph, q=q_ex, F=trial.F - rest, report=replace(rep, refined=r + 1))
            now = trial
        out.append(ph)
        say(f"refinement {r + 1}/{opts.refine_passes}, {side} support, phase {i + 1}/{len(mine)}: predicted "
            f"random-configuration error {now.error_m() * 1e3:.2f} mm (criterion {now.criterion():.4e})"
            + ("" if kept else "; the earlier phase kept"))
    return out


def best_refinement(lay: Layout, phases: list[DesignedPhase], new: dict) -> tuple[list, Design, str]:
    """Of the phases with both sides' refinements (``new[side]``), with one side's alone, the plan whose criterion
    is lowest: each side's pass kept only what lowered the criterion with the other side as it was, which both
    together need not (they share the upper body's parameters). The phases, their design and which was kept."""
    best = None
    for keep in (SIDES, SIDES[:1], SIDES[1:]):
        swap = {(ph.stance_k, ph.e): ph for side in keep for ph in new[side]}
        trial = [swap.get((ph.stance_k, ph.e), ph) for ph in phases]
        dsg = replace(lay.dsg, F=lay.dsg.F + sum(ph.F for ph in trial))
        if best is None or dsg.criterion() < best[1].criterion():
            which = "both feet's refinements kept" if len(keep) == 2 else f"the {keep[0]} foot's refinements kept"
            best = (trial, dsg, which)
    return best


def assembled(robot: Robot, lay: Layout, phases: list[DesignedPhase]) -> tuple[list, list[float], list[np.ndarray]]:
    """The plan's segments in order ``(q, support label, kind)``: per stance a transfer, the lift, the phases and
    the lowering, and the transfer back to the neutral posture; the history's times (s) and what each point of it
    adds (the lift with a stance's first phase, the lowering with its last)."""
    opts, n, F_lifts = lay.opts, lay.n_excite, lay.F_lifts
    half = opts.transfer_s / 2
    segments, times, increments = [], [0.0], [np.zeros_like(lay.dsg.F)]
    q_prev, T_prev, t_now = lay.neutral, lay.T_neutral, 0.0
    for k, side in enumerate(lay.sides):
        st, (up, down) = lay.stances[side], lay.lifts[side]
        dt = half if k == 0 else opts.transfer_s
        segments += [(transfer(robot, lay.feet, q_prev, st.down, T_prev, st.T_world_pelvis, dt, opts.rate_hz),
                      "double", "transfer"), (up, side, "lift")]
        for ph in (ph for ph in phases if ph.stance_k == k):
            segments.append((ph.q, side, "excite"))
            inc = ph.F + (F_lifts[side][0] if ph.e == 0 else 0.0)
            t_now += (dt + opts.lift_s if ph.e == 0 else 0.0) + opts.excite_s
            if ph.e == n - 1:
                segments.append((down, side, "lower"))
                inc = inc + F_lifts[side][1]
                t_now += opts.lift_s
            times.append(t_now)
            increments.append(inc)
        q_prev, T_prev = st.down, st.T_world_pelvis
    segments.append((transfer(robot, lay.feet, q_prev, lay.neutral, T_prev, lay.T_neutral, half, opts.rate_hz),
                     "double", "transfer"))
    return segments, times, increments


def design_history(dsg: Design, times: list[float], increments: list[np.ndarray]) -> PlanHistory:
    """The predicted random-configuration and walk errors (mm) after each point of the plan's history."""
    history = PlanHistory(times, [], [])
    probe = replace(dsg, F=np.zeros_like(dsg.F))
    for inc in increments:
        probe.F = probe.F + inc
        history.random_rms_mm.append(probe.error_m() * 1e3)
        history.walk_rms_mm.append(probe.walk_error_m() * 1e3)
    return history


def plan_summary(robot: Robot, motion: Motion, reports: list[ExciteReport], opts: PlanOptions,
                 t0: float) -> PlanSummary:
    """The plan's summary: the robot, the phases' IPOPT reports, the criterion, the design and the checks."""
    return PlanSummary(
        {**robot.spec.to_json(), "source_urdf": str(robot.spec.urdf)}, motion.duration_s, opts.rate_hz, tuple(reports),
        (f"A-optimal: tr(A (F + D^-1)^-1), A = S_random / e_random^2 + {opts.walk_weight:g} S_walk / "
                      "e_walk^2: the squared predicted RMS position error of the calibrated model on random pairs "
                      "of leg configurations within the joint limits, relative to the nominal model's e_random, "
                      "plus the same on the frame pairs of a walk; F the Fisher information of the consecutive "
                      "camera frames in single support, D the prior (sequential design, one excitation phase at "
                      "a time)"),
        {"noise_std": {"rot_rad": opts.noise[0], "trans_m": opts.noise[1]},
         "prior_std": {"trans_m": opts.prior[0], "rot_rad": opts.prior[1]}, "camera_rate_hz": opts.camera_rate_hz},
        motion_mod.check(robot, motion, opts.feet), opts, time.perf_counter() - t0)


def options_json(options: PlanOptions) -> dict:
    d = asdict(options)
    d["feet"] = asdict(options.feet)
    return d


def predicted(robot: Robot, motion: Motion, options: PlanOptions) -> dict:
    """What calibrating from the motion, and from a plain walk of the same duration, is predicted to give: both
    simulated on the nominal robot without noise and run through the calibration's pipeline (support detection,
    consecutive pairs); from their information and the design prior, the predicted RMS position error (the
    error's std; m -> mm) on random configurations and on a walk's frame pairs, the directions determined
    (posterior std below half the prior's, as :func:`poecal.estimation.identify.classify` counts them), the parameters
    leading them and the directions left weak; and the nominal model's errors."""
    limits = {k: robot.limits(c.joint_names) for k, c in robot.model.chains.items()}
    S = design.random_sensitivity(robot.model, limits, n=200, seed=options.seed + 1)
    S_walk = walk_sensitivity(robot, options.seed + 1)
    names = robot.model.param_names
    prior_var = design.prior_variance(names, options.prior[0], options.prior[1])
    w = residual.weights(*options.noise)
    zero = np.zeros_like(S)
    out = {"nominal": {"random_rms_mm": design.predicted_error(S, zero, prior_var) * 1e3,
                       "walk_rms_mm": design.predicted_error(S_walk, zero, prior_var) * 1e3, "determined": 0}}
    gait = sim_mod.Gait(duration_s=motion.duration_s, camera_rate_hz=options.camera_rate_hz)
    for name, sim in (("plan", sim_mod.simulate_motion(robot, motion, sim_mod.Noise(), actual=robot.model.nominal,
                                                       camera_rate_hz=options.camera_rate_hz)),
                      ("walk", sim_mod.simulate(robot, gait, sim_mod.Noise(), seed=1, actual=robot.model.nominal))):
        prep = prepare_logs(robot, sim.joint_log(), sim.pose_log())
        F = np.zeros_like(S)
        for side, (qa, qb, _) in prep.observations.pairs.items():
            F += design.information(robot.model.chains[side], qa, qb, w)
        lam, V = np.linalg.eigh(F)
        lam = np.where(lam > 1e-14 * lam.max(), lam, 0.0)  # rounding, not information (as the solver's own SVD)
        root = (V * np.sqrt(lam)) @ V.T  # root.T @ root = F
        ident = identify.classify(root, names, np.sqrt(prior_var), 1.0)
        out[name] = {"random_rms_mm": design.predicted_error(S, F, prior_var) * 1e3,
                     "walk_rms_mm": design.predicted_error(S_walk, F, prior_var) * 1e3,
                     "determined": ident.rank, "visible": ident.structural_rank,
                     "leading_parameters": list(ident.base_parameters),
                     "weak": ident.structural_rank - ident.rank,
                     "weak_directions": [d["label"] for d in ident.null_directions if d["kind"] == "weak"][:10],
                     "pairs": {k: int(v[0].shape[0]) for k, v in prep.observations.pairs.items()}}
    return out


def describe(robot: Robot, p: Plan, options: PlanOptions) -> dict:
    """``plan.json``: the plan's summary with its predicted gain (:func:`predicted`) and design history."""
    return {**p.summary.to_json(), "predicted": predicted(robot, p.motion, options), "history": p.history.to_json()}
