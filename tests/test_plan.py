"""poecal plan: the motion's constraints checked on the written motion.csv (and against yourdfpy's kinematics
and inertials), the design's pieces against finite differences, and the plan executed in simulation and
calibrated end to end, better than a walk of the same duration."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
import re
import warnings

import casadi as cs
import numpy as np
import pandas as pd
import pytest
from helpers import DYROS_DIR, one_line_error, run_cli

from poecal import datasets, inverse_kinematics
from poecal.estimation import evaluate
from poecal import simulate as S
from poecal.errors import InputError, SolveError
from poecal.estimation import design, residual
from poecal.geometry import inertia
from poecal.geometry.robot import Robot, RobotSpec
from poecal.walking import motion as M
from poecal.planning import constraints
from poecal.planning import excitation
from poecal.planning import options
from poecal.planning import postures
from poecal.planning import schedule
from poecal.planning import trajectory
from poecal.walking import motion

# the plan fixtures are computed once: the tests that use them run on one worker
same_worker = pytest.mark.xdist_group("plan")

yourdfpy = pytest.importorskip("yourdfpy")  # in the test extra; always installed by .ci/run
DURATION_S = 15.0


def ydf(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return yourdfpy.URDF.load(str(path), load_meshes=False, build_collision_scene_graph=False,
                                  load_collision_meshes=False)


@pytest.fixture(scope="module")
def dyros_plan(tmp_path_factory):
    """A 15 s DYROS-JET plan written by ``poecal plan`` (the URDF has no inertials)."""
    out = tmp_path_factory.mktemp("plan") / "plan"
    r = run_cli("plan", "--urdf", DYROS_DIR / "nominal.urdf", "--left-foot", "L_Sole", "--right-foot", "R_Sole",
                "--camera", "Camera", "--pelvis", "base_link", "--duration", DURATION_S, "--seed", 0, "--workers", 2,
                "--out", out)
    assert r.returncode == 0, r.stderr
    assert "no inertials: the pelvis stands in for the centre of mass" in r.stderr
    return out, r


def talos() -> Robot:
    """TALOS with torso and head frozen (example-robot-data's URDF, with inertials)."""
    try:
        return Robot.load(datasets.robot_spec("talos"))
    except InputError:
        pytest.skip("example-robot-data is not installed (.ci/run installs it: pip install --no-deps "
                    "example-robot-data)")


@pytest.fixture(scope="module")
def talos_plan():
    """A 15 s TALOS plan (inertials from the URDF; torso and head frozen) from the library."""
    robot = talos()
    opts = options.PlanOptions(duration_s=DURATION_S)
    return robot, schedule.plan(robot, opts), opts


def empty_design(robot, opts, n: int) -> design.Design:
    """The planner's design before any motion: no information, the random sensitivity of ``n`` pairs."""
    limits = {k: robot.limits(c.joint_names) for k, c in robot.model.chains.items()}
    return design.Design(design.random_sensitivity(robot.model, limits, n=n, seed=0),
                    design.prior_variance(robot.model.param_names, *opts.prior), residual.weights(*opts.noise),
                    np.zeros((robot.model.n_params,) * 2))


def left_phase_ends(robot, opts, seed: int):
    """A left stance, its constraints, an empty design and the posture the next phase travels to from the lifted
    posture (of a pool of 100), and the generator that drew them."""
    st = postures.stance_postures(robot, opts)[0]["left"]
    cons = constraints.constraint_functions(robot, "left", opts)
    rng = np.random.default_rng(seed)
    dsg = empty_design(robot, opts, n=50)
    target = excitation.next_posture(robot, st, dsg, opts, rng, cons, st.up, postures.posture_pool(robot, st, opts, cons, rng, 100))
    return st, cons, dsg, target, rng


def assert_keeps_the_contract(robot, motion, opts, checks):
    """Every constraint of the plan's contract, on the nominal kinematics of the written motion."""
    assert motion.rate_hz >= 100 - 1e-9 and np.all(np.diff(motion.time_s) > 0)
    assert set(motion.support) <= {"left", "right", "double"}
    assert {"left", "right", "double"} <= set(motion.support)
    assert checks["limit_margin_min"] >= opts.limit_margin_rad - 1e-9
    assert checks["velocity_max"] <= opts.velocity_rad_s + 1e-9
    assert checks["velocity_urdf_share_max"] <= 1.0 + 1e-9
    assert checks["acceleration_max"] <= opts.acceleration_rad_s2 + 1e-9
    assert checks["swing_clearance_min_m"] >= -1e-9  # the swing sole never below the support sole's plane
    assert checks["double_support_offplane_max"] <= 1e-9
    assert checks["com_margin_min_m"] >= opts.feet.com_margin_m - 1e-9
    assert checks["zmp_margin_min_m"] >= opts.feet.com_margin_m - 1e-9
    # the joints' torques within their share of the URDF efforts (at the constraint samples; between them, and
    # by the written motion's central differences, within 5 % of it); none where the URDF has no inertials
    assert 0.0 <= checks["effort_share_max"] <= 1.05 * opts.effort_share
    assert (checks["effort_share_max"] > 0.1) == M.has_inertials(robot.description)
    # C2: no jump in acceleration (a jerk this small at 100 Hz is a continuous acceleration)
    h = np.diff(motion.time_s)[0]
    jerk = np.diff(motion.q, 3, axis=0) / h**3
    assert np.abs(jerk).max() < 100.0


@same_worker
def test_dyros_plan_keeps_every_constraint_on_the_written_motion(dyros_plan):
    out, _ = dyros_plan
    robot = Robot.load(RobotSpec.from_dir(out))
    header = (out / "motion.csv").read_text().splitlines()[0].split(",")
    assert header == ["time", *robot.joint_names, "support"]
    motion = M.read_motion(out / "motion.csv", robot.joint_names)
    summary = json.loads((out / "plan.json").read_text())
    opts = options.PlanOptions()
    checks = M.check(robot, motion, opts.feet)
    assert checks == pytest.approx(summary["checks"], abs=1e-12)
    assert_keeps_the_contract(robot, motion, opts, checks)
    assert abs(motion.duration_s - DURATION_S) < 0.05
    # the same facts from yourdfpy's kinematics of the URDF
    ref = ydf(out / "nominal.urdf")
    rng = np.random.default_rng(0)
    corners = np.c_[opts.feet.corners(), np.ones(4)]
    for k in rng.choice(len(motion.time_s), 150, replace=False):
        ref.update_cfg(dict(zip(motion.joint_names, motion.q[k])))
        s = motion.support[k]
        if s == "double":
            T = ref.get_transform("R_Sole", "L_Sole")
            assert abs(T[2, 3]) < 1e-9 and np.abs(T[2, :2]).max() < 1e-9  # flat on one plane
        else:
            sole, swing = ("L_Sole", "R_Sole") if s == "left" else ("R_Sole", "L_Sole")
            T = ref.get_transform(swing, sole)
            assert (T @ corners.T)[2].min() >= -1e-9
            pelvis = ref.get_transform("base_link", sole)[:2, 3]  # the centre of mass of a URDF without inertials
            half = np.array([opts.feet.length_m, opts.feet.width_m]) / 2 - opts.feet.com_margin_m
            assert np.all(np.abs(pelvis) <= half + 1e-9)


@same_worker
def test_dyros_plan_predicts_more_than_a_walk_and_draws_it(dyros_plan):
    out, r = dyros_plan
    summary = json.loads((out / "plan.json").read_text())
    pred = summary["predicted"]
    assert pred["plan"]["random_rms_mm"] < 0.4 * pred["walk"]["random_rms_mm"] < 0.4 * pred["nominal"]["random_rms_mm"]
    assert pred["plan"]["determined"] > 2 * pred["walk"]["determined"]
    assert "A-optimal" in summary["criterion"]
    hist = summary["history"]["random_rms_mm"]
    assert all(b <= a + 1e-9 for a, b in zip(hist, hist[1:]))  # each phase adds information
    # the refinement pass re-optimised each foot's phase knowing the other's and kept the better plan (by the
    # criterion: random configurations and walking); the history's end is the prediction of the written motion
    # itself, recomputed from motion.csv
    number = r"([0-9.]+) mm \(criterion ([0-9.e+-]+)\)"
    drafts = [float(x) for x in re.search(r"both feet's phases: .*?error " + number, r.stderr).groups()]
    refined = [float(x) for x in re.search(r"refinement 1/1: .*?error " + number, r.stderr).groups()]
    assert refined[1] <= drafts[1]
    refined = refined[0]
    robot = Robot.load(RobotSpec.from_dir(out))
    motion = M.read_motion(out / "motion.csv", robot.joint_names)
    opts = options.PlanOptions(duration_s=DURATION_S)
    dsg = empty_design(robot, opts, n=200)
    for side in ("left", "right"):  # each single-support segment of the motion, at the camera's rate
        rows = np.flatnonzero(motion.support == side)
        for seg in np.split(rows, np.flatnonzero(np.diff(rows) > 1) + 1):
            excitation.add_segment(dsg, robot, motion.q[seg], side, replace(opts, rate_hz=motion.rate_hz))
    # (the planner adds each segment's own pairs; the blocks here also pair across segments: ~1 % apart)
    assert dsg.error_m() * 1e3 == pytest.approx(hist[-1], rel=0.02) and hist[-1] == pytest.approx(refined, abs=0.01)
    assert (out / "plan.png").stat().st_size > 20_000
    assert "the plan" in r.stdout and "simulate it: poecal simulate" in r.stdout


@same_worker
def test_the_plan_is_the_same_found_on_two_processes_or_one(dyros_plan):
    """The fixture's plan found its two feet's phases on two processes (``--workers 2``); in this process, one
    side after the other, the same options give the same motion to the last bit and the same IPOPT reports."""
    out, r = dyros_plan
    robot = Robot.load(RobotSpec.from_dir(out))
    p = schedule.plan(robot, options.PlanOptions(duration_s=DURATION_S, seed=0), workers=1)
    written = M.read_motion(out / "motion.csv", robot.joint_names)
    np.testing.assert_array_equal(p.motion.q, written.q)
    np.testing.assert_array_equal(p.motion.support, written.support)
    phases = json.loads((out / "plan.json").read_text())["phases"]
    assert [ph.to_json() for ph in p.summary.phases] == phases and len(phases) >= 2
    with pytest.raises(InputError, match=r"^workers is 0; give 1 or more processes$"):
        schedule.plan(robot, options.PlanOptions(duration_s=DURATION_S), workers=0)


@same_worker
def test_simulated_plan_calibrates_random_configurations_far_better_than_a_walk(dyros_plan, tmp_path):
    """The plan executed by a perturbed robot (paper noise) and calibrated by the default ``poecal calibrate``
    against a walk of the same duration: random configurations and the held-out walk."""
    out, _ = dyros_plan
    robot = Robot.load(RobotSpec.from_dir(out))
    summary = json.loads((out / "plan.json").read_text())
    errors = {}
    for name, extra in (("plan", ["--motion", out / "motion.csv"]), ("walk", ["--duration", DURATION_S])):
        sim = tmp_path / f"sim-{name}"
        r = run_cli("simulate", "--robot", out, *extra, "--actual", "random", "--seed", 2, "--noise", "paper",
                    "--out", sim)
        assert r.returncode == 0, r.stderr
        if name == "plan":  # the detected pairs are the ones plan.json predicted from (encoders are exact)
            p = summary["predicted"]["plan"]["pairs"]
            assert f"left {p['left']}, right {p['right']}" in r.stdout
        res = tmp_path / f"cal-{name}"
        r = run_cli("calibrate", "--urdf", out / "nominal.urdf", "--joints", sim / "joints.csv", "--poses",
                    sim / "camera.tum", "--left-foot", "L_Sole", "--right-foot", "R_Sole", "--camera", "Camera",
                    "--pelvis", "base_link", "--noise-std", "0.11547mm,0.057735mrad", "--no-report", "--out", res)
        assert r.returncode == 0, r.stderr
        params = pd.read_parquet(res / "parameters.parquet").set_index("name").loc[list(robot.model.param_names)]
        actual = pd.read_parquet(sim / "true_parameters.parquet")["actual"].to_numpy()
        random = evaluate.random_configuration_errors(robot, params["calibrated"].to_numpy(), actual, n=300)
        held = evaluate.walk_errors(S.simulate(robot, S.Gait(), S.Noise(), seed=11, actual=actual),
                                    params["calibrated"].to_numpy())[0]
        nominal = evaluate.random_configuration_errors(robot, robot.model.nominal, actual, n=300)
        errors[name] = (random.mean(), held.mean(), nominal.mean())
    (plan_random, plan_held, nominal), (walk_random, walk_held, _) = errors["plan"], errors["walk"]
    # measured with this seed: random configurations nominal 21.7 mm, walk 13.6 mm, plan 2.6 mm (0.12 x nominal);
    # held-out walk 0.177 mm from the walk, 0.124 mm from the plan (seeds 1-5: plan 0.12-0.30 x nominal)
    assert plan_random < 0.25 * nominal and plan_random < 0.35 * walk_random
    assert plan_held < 1.2 * walk_held


def test_the_planners_zero_moment_point_is_every_links_against_yourdfpy():
    """The plan's ZMP constraint is the zero-moment point of every body's mass, each with its own acceleration
    (a point mass at the centre of mass missed a swinging leg's share: a TALOS plan it called 22 mm inside the
    sole had its links' ZMP 22 mm outside, and fell under physics). Checked against the ZMP of every URDF
    link's mass, positioned by yourdfpy and accelerated by central differences along q + qd t + qdd t^2 / 2,
    in a fast swing of the free leg."""
    robot = talos()
    opts = options.PlanOptions()
    cons = constraints.constraint_functions(robot, "left", opts)
    names = robot.joint_names
    rng = np.random.default_rng(3)
    q0 = np.zeros(len(names))
    for j in names:
        if j.startswith("leg_"):
            q0[names.index(j)] = rng.uniform(-0.2, 0.2)
    qd = np.array([rng.uniform(-1.0, 1.0) if j.startswith("leg_right") else 0.0 for j in names])
    qdd = np.array([rng.uniform(-4.0, 4.0) if j.startswith("leg_right") else 0.0 for j in names])
    got = np.asarray(cons.dynamic(q0, qd, qdd)).ravel()[:2]
    ref, sole, h, g = ydf(robot.spec.urdf), robot.spec.left_foot, 1e-3, inertia.GRAVITY_M_S2
    pos = []
    for t in (-h, 0.0, h):
        ref.update_cfg({**robot.spec.freeze, **dict(zip(names, q0 + qd * t + qdd * t**2 / 2))})
        pos.append([(link.inertial.mass, (ref.get_transform(name, sole) @ (link.inertial.origin
                     if link.inertial.origin is not None else np.eye(4)))[:3, 3])
                    for name, link in ref.link_map.items() if link.inertial is not None and link.inertial.mass > 0])
    m = np.array([a for a, _ in pos[1]])
    P = np.array([[b for _, b in row] for row in pos])  # (3 times, links, 3)
    a = (P[2] - 2 * P[1] + P[0]) / h**2
    w = m * (g + a[:, 2])
    want = (w @ P[1][:, :2] - (m * P[1][:, 2]) @ a[:, :2]) / w.sum()
    np.testing.assert_allclose(got, want, atol=2e-6)
    c = (m @ P[1]) / m.sum()
    c_acc = (m @ a) / m.sum()
    point = c[:2] - c[2] * c_acc[:2] / (g + c_acc[2])
    assert np.abs(point - want).max() > 0.005  # the point-mass model is centimetres off in such a swing


@same_worker
def test_talos_plan_balances_its_centre_of_mass_from_the_urdf_inertials(talos_plan):
    robot, p, opts = talos_plan
    checks = M.check(robot, p.motion, opts.feet)
    assert checks == pytest.approx(p.summary.checks, abs=1e-12)
    assert_keeps_the_contract(robot, p.motion, opts, checks)
    # the centre of mass in the support sole's frame from yourdfpy's transforms and inertials
    ref = ydf(robot.spec.urdf)
    rng = np.random.default_rng(1)
    single = np.flatnonzero(p.motion.support != "double")
    com = {s: M.centre_of_mass(robot, p.motion, getattr(robot.spec, f"{s}_foot")) for s in ("left", "right")}
    for k in rng.choice(single, 12, replace=False):
        cfg = {**robot.spec.freeze, **dict(zip(p.motion.joint_names, p.motion.q[k]))}
        ref.update_cfg(cfg)
        side = p.motion.support[k]
        sole = getattr(robot.spec, f"{side}_foot")
        acc, total = np.zeros(3), 0.0
        for name, link in ref.link_map.items():
            if link.inertial is None or link.inertial.mass <= 0:
                continue
            origin = link.inertial.origin if link.inertial.origin is not None else np.eye(4)
            acc += link.inertial.mass * (ref.get_transform(name, sole) @ origin)[:3, 3]
            total += link.inertial.mass
        np.testing.assert_allclose(com[side][k], acc / total, atol=1e-9)
        half = np.array([opts.feet.length_m, opts.feet.width_m]) / 2 - opts.feet.com_margin_m
        assert np.all(np.abs(acc[:2] / total) <= half + 1e-9)


@same_worker
def test_talos_plan_keeps_its_feet_under_physics_within_the_efforts_it_planned(talos_plan):
    """The 15 s TALOS plan executed under MuJoCo by the robot deformed (``--actual random --seed 1``): no fall
    (a 60 s plan that asked its knee for 1.15x its URDF effort fell at 4.3 s), the chain joints' applied torques
    below their efforts (the plan kept 0.8 of them) and the support sole never unloaded while the plan has the
    swing sole 1.5 cm or more off the floor. The sole sensors' centre of pressure, 30 mm inside the sole by the plan's checks of
    the nominal robot, touches an edge for 29 ms in the deformed robot's second stance (measured)."""
    pytest.importorskip("mujoco")  # in the physics extra; .ci/run installs it
    from poecal.physics.walk import simulate_physics

    robot, p, opts = talos_plan
    sim = simulate_physics(robot, None, S.Noise.preset("paper"), seed=1, actual=S.random_actual(robot.model, 1),
                           motion=p.motion)
    assert sim.physics["phases"] >= 2
    assert p.summary.checks["effort_share_max"] <= 1.05 * opts.effort_share
    assert sim.physics["effort_share_max"] < 1.0  # what the deformed robot needed, at most its effort
    assert sim.physics["cop_margin_min_mm"] > -1.0  # on the sole, never lifted
    # the swing sole, a centimetre or two lower than planned, still carries up to 263 N as the plan lifts it
    # (measured): never the robot's weight
    assert sim.physics["swing_load_max_n"] < 0.5 * sim.physics["mass_kg"] * 9.81


# ----------------------------------------------------------------------------------------------------------------
# the pieces


def test_basis_derivatives_match_finite_differences_and_vanish_at_the_ends():
    s = np.linspace(0.01, 0.99, 50)
    h = 1e-6
    for d in (1, 2):
        fd = (trajectory.basis(s + h, 6, d - 1) - trajectory.basis(s - h, 6, d - 1)) / (2 * h)
        np.testing.assert_allclose(trajectory.basis(s, 6, d), fd, atol=1e-5 * max(1.0, np.abs(fd).max()))
    for d in (0, 1, 2):
        assert np.abs(trajectory.basis(np.array([0.0, 1.0]), 6, d)).max() == 0.0


def test_lumped_centre_of_mass_matches_every_link_summed():
    robot = talos()
    names = robot.joint_names
    f = inertia.centre_of_mass_function(robot.description, robot.spec.right_foot, names,
                                        tuple(sorted(robot.spec.freeze.items())))
    rng = np.random.default_rng(2)
    for _ in range(5):
        q = rng.uniform(-0.6, 0.6, len(names))
        every_link = inertia.centre_of_mass(robot.description, robot.spec.right_foot,
                                            {**robot.spec.freeze, **dict(zip(names, q))})
        np.testing.assert_allclose(np.asarray(f(q)).ravel(), every_link, atol=1e-13)
    bodies = inertia.rigid_bodies(robot.description, robot.spec.right_foot, names, robot.spec.freeze)
    assert len(bodies) == len(names) + 1  # one body per moving joint, and the foot's
    assert sum(m for m, _ in bodies.values()) == pytest.approx(inertia.total_mass(robot.description))


@pytest.mark.parametrize("name", ["dyros_jet", "talos"])
def test_the_planners_compiled_constraints_equal_the_symbolic_ones(name, dyros):
    """The planner evaluates its constraints and their Jacobians as compiled C (the kernel cache): the same
    numbers as CasADi's virtual machine of the symbolic functions, at random postures, speeds and accelerations;
    so does the objective's whitened Jacobian."""
    robot = dyros if name == "dyros_jet" else talos()
    opts = options.PlanOptions()
    fast = constraints.constraint_functions(robot, "left", opts)
    ref = constraints.constraint_functions(robot, "left", opts, compile=False)
    assert fast.dynamic_jac.class_name() == "External" and ref.dynamic_jac.class_name() == "SXFunction"
    rng = np.random.default_rng(7)
    n = len(robot.joint_names)
    q, qd, qdd = rng.uniform(-0.5, 0.5, n), rng.normal(0, 1, n), rng.normal(0, 4, n)
    for f, g, args in ((fast.static, ref.static, (q,)), (fast.static_jac, ref.static_jac, (q,)),
                       (fast.dynamic, ref.dynamic, (q, qd, qdd)), (fast.dynamic_jac, ref.dynamic_jac, (q, qd, qdd))):
        for a, b in zip(f(*args) if f.n_out() > 1 else [f(*args)], g(*args) if g.n_out() > 1 else [g(*args)]):
            b = np.asarray(b)
            assert np.abs(b).max() > 0
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
    chain = robot.model.chains["left"]
    w = tuple(residual.weights(*opts.noise))
    qa, qb = rng.uniform(-0.5, 0.5, (2, chain.n_joints))
    b = np.asarray(design.pair_jacobian_transposed(chain, w)(qa, qb))
    np.testing.assert_allclose(np.asarray(design.compiled_jacobian_transposed(chain, w)(qa, qb)), b, rtol=1e-12,
                               atol=1e-12 * np.abs(b).max())


def test_the_kernels_built_ahead_are_the_ones_the_planner_loads(dyros, monkeypatch):
    """A plan starts compiling its kernels from its start (:func:`schedule.build_kernels_ahead`): the same
    libraries (by cache key) as the planner's own calls then load, each compiled, none missed and none extra;
    the first side's before the second's."""
    from concurrent.futures import ThreadPoolExecutor

    from poecal.estimation import kernel_cache

    robot = talos()
    opts = options.PlanOptions()
    w = residual.weights(*opts.noise)
    ahead: list[str] = []
    seen: list[tuple[str, bool]] = []
    real_ahead, real_load = kernel_cache.compile_ahead, kernel_cache.load_kernel

    def asked(kernel, pool):
        ahead.append(kernel.library)
        return real_ahead(kernel, pool)

    def recording(build, function, key, *args, **kwargs):
        f, is_compiled = real_load(build, function, key, *args, **kwargs)
        seen.append((f"{function}_{key}", is_compiled))
        return f, is_compiled

    monkeypatch.setattr(kernel_cache, "compile_ahead", asked)
    monkeypatch.setattr(kernel_cache, "load_kernel", recording)
    with ThreadPoolExecutor(max_workers=1) as pool:
        schedule.build_kernels_ahead(robot, {s: constraints.constraint_functions(robot, s, opts, compile=False)
                                             for s in ("left", "right")}, w, pool)
    assert not seen  # nothing loaded while building ahead
    built_ahead = list(ahead)  # (the planner's compiled constraints then compile their functions ahead too)
    for side in ("left", "right"):
        inverse_kinematics.ik_function(robot.legs.chains[side])
        design.compiled_jacobian_transposed.cache_clear()  # (a loaded kernel is kept: load it again)
        design.compiled_jacobian_transposed(robot.model.chains[side], tuple(float(x) for x in w))
        constraints.constraint_functions(robot, side, opts)
    assert all(c for _, c in seen)
    assert sorted(built_ahead) == sorted(k for k, _ in seen) and len(seen) == 2 + 2 * 5
    assert (max(i for i, k in enumerate(built_ahead) if "left" in k)
            < min(i for i, k in enumerate(built_ahead) if "right" in k))


def test_pair_information_matches_a_finite_difference_jacobian_of_the_residual(dyros):
    chain = dyros.model.chains["left"]
    rng = np.random.default_rng(3)
    lim = dyros.limits(chain.joint_names)
    qa = rng.uniform(lim[:, 0], lim[:, 1], (4, chain.n_joints))
    qb = qa + rng.normal(0, 0.05, qa.shape)
    w = residual.weights(*options.PAPER_NOISE)  # the plan's (one compiled kernel)
    F = design.information(chain, qa, qb, w)
    import casadi as cs

    p = cs.SX.sym("p", chain.n_params)
    a, b = cs.SX.sym("a", chain.n_joints), cs.SX.sym("b", chain.n_joints)
    dg = cs.SX.sym("dg", 4, 4)
    r = cs.Function("r", [a, b, dg, p], [residual.relative_residual(chain, a, b, dg, p)])
    ref = np.zeros_like(F)
    h = 1e-6
    for k in range(qa.shape[0]):
        dg_n = chain.relative_pose(qa[k], qb[k])
        J = np.column_stack([
            (np.asarray(r(qa[k], qb[k], dg_n, chain.nominal + h * e)).ravel()
             - np.asarray(r(qa[k], qb[k], dg_n, chain.nominal - h * e)).ravel()) / (2 * h)
            for e in np.eye(chain.n_params)])
        ref += (w[:, None] * J).T @ (w[:, None] * J)
    np.testing.assert_allclose(F, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())


def test_the_planners_symbolic_information_and_criterion_match_numpy_and_their_gradient(dyros):
    """The objective's information of a phase's consecutive samples (the pairs' Jacobians side by side, one
    product) equals the numeric information of the same pairs; the A-optimal criterion by LAPACK's LU equals
    numpy's inverse; its gradient is the central difference along a random direction."""
    chain = dyros.model.chains["left"]
    rng = np.random.default_rng(4)
    lim = dyros.limits(chain.joint_names)
    Qn = rng.uniform(lim[:, 0], lim[:, 1], (1, chain.n_joints)) + np.cumsum(rng.normal(0, 0.03, (21, chain.n_joints)),
                                                                            axis=0)
    w = residual.weights(*options.PAPER_NOISE)  # the plan's (one compiled kernel)
    Q = cs.MX.sym("Q", *Qn.shape)
    F = design.symbolic_information(chain, Q, w)
    ref = design.information(chain, Qn[:-1], Qn[1:], w)
    np.testing.assert_allclose(np.asarray(cs.Function("F", [Q], [F])(Qn)), ref, rtol=1e-9,
                               atol=1e-9 * np.abs(ref).max())
    P = chain.n_params
    A = rng.normal(size=(P, P))
    A = A @ A.T
    prior = np.diag(1 / np.full(P, 0.005**2))
    crit = design.a_optimal(A, cs.DM(prior) + F)
    f = cs.Function("f", [Q], [crit])
    assert float(f(Qn)) == pytest.approx(design.a_optimal(A, prior + ref), rel=1e-9)
    grad = np.asarray(cs.Function("g", [Q], [cs.gradient(crit, Q)])(Qn))
    d = rng.normal(size=Qn.shape)
    h = 1e-6
    fd = (float(f(Qn + h * d)) - float(f(Qn - h * d))) / (2 * h)
    assert float(np.sum(grad * d)) == pytest.approx(fd, rel=1e-5)


def test_zero_moment_point_of_a_constant_acceleration():
    t = np.arange(200) / 100.0
    a, h = 0.5, 0.8
    com = np.c_[0.5 * a * t**2, np.zeros_like(t), np.full_like(t, h)]
    zmp = M.zero_moment_point(com, 100.0)
    np.testing.assert_allclose(zmp[5:-5, 0], com[5:-5, 0] - h * a / inertia.GRAVITY_M_S2, atol=1e-9)


@same_worker
def test_a_bad_plan_or_motion_is_named_in_one_line(tmp_path, dyros_plan):
    out, _ = dyros_plan
    r = run_cli("plan", "--urdf", DYROS_DIR / "nominal.urdf", "--left-foot", "L_Sole", "--right-foot", "R_Sole",
                "--camera", "Camera", "--duration", 5, "--out", tmp_path / "p")
    assert one_line_error(r) and "--duration" in r.stderr and not (tmp_path / "p").exists()
    # a balance margin that, widened at the samples, leaves the sole no area (it left IPOPT "overconstrained")
    r = run_cli("plan", "--urdf", DYROS_DIR / "nominal.urdf", "--left-foot", "L_Sole", "--right-foot", "R_Sole",
                "--camera", "Camera", "--balance-margin", 0.04, "--out", tmp_path / "p")
    assert one_line_error(r) and "--balance-margin 0.04" in r.stderr and "--sole" in r.stderr, r.stderr
    assert not (tmp_path / "p").exists()
    # an effort share beyond the motors' whole effort
    r = run_cli("plan", "--urdf", DYROS_DIR / "nominal.urdf", "--left-foot", "L_Sole", "--right-foot", "R_Sole",
                "--camera", "Camera", "--effort-share", 1.5, "--out", tmp_path / "p")
    assert one_line_error(r) and "--effort-share 1.5" in r.stderr and "at most 1" in r.stderr, r.stderr
    assert not (tmp_path / "p").exists()
    # a swing height the lifted sole already exceeds
    r = run_cli("plan", "--urdf", DYROS_DIR / "nominal.urdf", "--left-foot", "L_Sole", "--right-foot", "R_Sole",
                "--camera", "Camera", "--swing-height", 0.05, "--out", tmp_path / "p")
    assert one_line_error(r) and "--swing-height 0.05 (0.0447 m of this robot's 0.894 m legs) is not above the " \
        "lifted sole's 0.08 m" in r.stderr, r.stderr
    assert not (tmp_path / "p").exists()
    text = (out / "motion.csv").read_text().splitlines()
    for name, lines, says in (
            ("label", [text[0], text[1], text[2].rsplit(",", 1)[0] + ",walking"], "support 'walking'"),
            ("time", [text[0], text[2], text[1]], "does not increase"),
            ("column", [text[0].replace("L_KneePitch", "knee"), *text[1:5]], "L_KneePitch")):
        bad = tmp_path / f"{name}.csv"
        bad.write_text("\n".join(lines) + "\n")
        r = run_cli("simulate", "--robot", out, "--motion", bad, "--actual", "random", "--out", tmp_path / name)
        assert one_line_error(r) and says in r.stderr and str(bad) in r.stderr, r.stderr


def test_demo_shows_nominal_walk_and_plan_side_by_side(tmp_path):
    out = tmp_path / "demo"
    r = run_cli("demo", "--plan", "--out", out)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if ln.strip().startswith("random configurations"))
    nominal, walk, planned = (float(x) for x in line.split()[2::2])
    # measured: 62.65 mm nominal (the paper's Table I deformation), 40.68 from the walk, 3.45 from the plan
    assert planned < 0.2 * walk < 0.2 * nominal
    from poecal.outputs import results

    res = results.read(out)  # the plan's files are part of the verified result folder
    assert (res.folder / "plan" / "motion.csv").is_file() and (res.folder / "plan" / "plan.png").is_file()
    # the plan's calibration is kept as a URDF beside its plan, and it is the model the evaluation scored
    from poecal.geometry.robot import Robot, RobotSpec

    robot = Robot.load(res.robot_spec("nominal"))
    kept = Robot.load(RobotSpec.from_json({**robot.spec.to_json(), "urdf": str(res.folder / "plan" / "calibrated.urdf")},
                                          "plan"))
    actual = Robot.load(RobotSpec.from_json({**robot.spec.to_json(), "urdf": str(res.folder / "inputs" / "actual.urdf")},
                                            "actual"))
    from poecal.estimation import evaluate

    again = evaluate.random_configuration_errors(robot, kept.model.nominal, actual.model.nominal, n=500).mean()
    assert again == pytest.approx(res.summary["evaluation"]["random configurations"]["calibrated_from_plan_mm"],
                                  rel=1e-9)
    assert res.summary["evaluation"]["random configurations"]["calibrated_from_plan_mm"] == pytest.approx(planned,
                                                                                                          abs=1e-3)


@pytest.mark.parametrize("name", ["dyros_jet", "talos"])
def test_a_phase_travels_to_a_far_feasible_posture_and_keeps_every_constraint(name, dyros):
    """The excitation phases of a long stance travel between postures drawn from the whole feasible set: the
    drawn postures keep the static constraints (measured by :func:`poecal.walking.motion.check`, not the planner's
    symbolic constraints), the chosen destination lowers the criterion more than staying, and the phase IPOPT
    shapes around the move keeps every bound of the contract."""
    robot = dyros if name == "dyros_jet" else talos()
    opts = options.PlanOptions(excite_s=3.0, candidates=15, pool=200)
    stances, _, _ = postures.stance_postures(robot, opts)
    st = stances["right"]
    cons = constraints.constraint_functions(robot, "right", opts)
    rng = np.random.default_rng(4)
    pool = postures.posture_pool(robot, st, opts, cons, rng, opts.pool)
    assert pool.shape[0] == opts.pool
    drawn = M.Motion(np.arange(len(pool)) * 10.0, robot.joint_names, pool, np.full(len(pool), "right"))
    c = M.check(robot, drawn, opts.feet)
    assert c["limit_margin_min"] >= opts.limit_margin_rad
    assert c["com_margin_min_m"] >= opts.feet.com_margin_m
    assert c["swing_clearance_min_m"] >= opts.clearance_m
    assert c["swing_height_max_m"] <= opts.swing_height * postures.footprints(robot)[1]  # a swing leg not kicked
    assert c["pelvis_height_diff_min_m"] >= opts.epsilon_m
    # far apart: each support-chain joint spread over twice the range a whole walk uses (measured: 2.5-4x on
    # DYROS-JET's ankle roll and knee, 10x on its hip roll)
    ic = [robot.joint_names.index(j) for j in robot.model.chains["right"].joint_names]
    walk = S.simulate(robot, S.Gait(), S.Noise(), seed=1, actual=robot.model.nominal).truth_q[:, ic]
    assert np.all(np.ptp(pool[:, ic], axis=0) > 2 * np.ptp(walk, axis=0))
    dsg = empty_design(robot, opts, n=100)
    target = excitation.next_posture(robot, st, dsg, opts, rng, cons, st.up, pool)
    assert not np.array_equal(target, st.up) and any(np.array_equal(target, p) for p in pool)
    q, _ = excitation.excite(robot, st, dsg, opts, rng, cons, st.up, target)
    q = np.vstack([q, target])
    phase = M.Motion(np.arange(len(q)) / opts.rate_hz, robot.joint_names, q, np.full(len(q), "right"))
    c = M.check(robot, phase, opts.feet)
    assert c["limit_margin_min"] >= opts.limit_margin_rad - 1e-9
    assert c["velocity_max"] <= opts.velocity_rad_s and c["acceleration_max"] <= opts.acceleration_rad_s2
    assert c["com_margin_min_m"] >= opts.feet.com_margin_m and c["zmp_margin_min_m"] >= opts.feet.com_margin_m
    assert c["swing_clearance_min_m"] > 0.0  # (the clearance is kept at the optimiser's samples)
    assert c["swing_height_max_m"] <= opts.swing_height * postures.footprints(robot)[1] + 0.01  # (and the height)
    np.testing.assert_allclose(q[0], st.up, atol=1e-12)
    assert np.abs(np.diff(q[-3:], axis=0)).max() * opts.rate_hz < 0.01  # at rest at the destination (rad/s)
    before = design.predicted_error(dsg.S, dsg.F, dsg.prior_var)
    excitation.add_segment(dsg, robot, q, "right", opts)
    assert dsg.error_m() < 0.9 * before


@pytest.mark.parametrize("name", ["dyros_jet", "talos"])
def test_phase_constraint_jacobian_is_the_finite_difference_of_the_constraints(name, dyros):
    """The excitation's constraints carry their Jacobian in the coefficients by the chain rule (each sample's
    Jacobian in q, q', q'' times the basis there): it is the central difference of the constraints themselves,
    and CasADi's own AD of them, on DYROS-JET (the pelvis as centre of mass) and TALOS (the URDF's inertials)."""
    robot = dyros if name == "dyros_jet" else talos()
    opts = options.PlanOptions(excite_s=2.0, samples_per_s=6.0)
    st = postures.stance_postures(robot, opts)[0]["left"]
    cons = constraints.constraint_functions(robot, "left", opts)
    rng = np.random.default_rng(3)
    target = postures.posture_pool(robot, st, opts, cons, rng, 1)[0]
    g, lbg, ubg = constraints.phase_constraints(robot, "left", opts, cons, st.up, target)
    nv = len(constraints.phase_variables(robot, "left"))
    assert lbg.shape == ubg.shape == (g.size1_out(0),) and g.size1_in(0) == opts.bases * nv
    x = rng.normal(0.0, 0.05, g.size1_in(0))
    xs = cs.MX.sym("x", x.size)
    J = np.asarray(cs.Function("phase_jacobian", [xs], [cs.jacobian(g(xs), xs)])(x))
    h = 1e-6
    fd = np.column_stack([(np.asarray(g(x + h * e)) - np.asarray(g(x - h * e))).ravel() / (2 * h)
                          for e in np.eye(x.size)])
    assert np.abs(J).max() > 1.0  # (not a vacuous comparison)
    np.testing.assert_allclose(J, fd, atol=1e-6 * np.abs(J).max(), rtol=1e-5)
    symbolic = constraints.constraint_functions(robot, "left", opts, compile=False)  # what CasADi can differentiate
    g_ad = constraints.phase_constraints(robot, "left", opts, symbolic, st.up, target, chain_rule=False)[0]  # its AD
    J_ad = np.asarray(cs.Function("phase_jacobian_ad", [xs], [cs.jacobian(g_ad(xs), xs)])(x))
    np.testing.assert_allclose(J, J_ad, atol=1e-12 * np.abs(J).max(), rtol=1e-12)


def test_each_destination_is_chosen_from_its_own_fresh_candidates(dyros, monkeypatch):
    """A side's posture pool holds the candidates its phases try (``candidates`` for each destination, each set
    drawn apart), not ``pool``: a 60 s DYROS-JET plan (its excitation the move alone here) draws that many,
    and its destinations are chosen from consecutive blocks of them."""
    pools, blocks = {}, []
    real_pool, real_next = schedule.posture_pool, schedule.next_posture

    def pool(robot, st, opts, cons, rng, n):
        pools[st.side] = (n, real_pool(robot, st, opts, cons, rng, n))
        return pools[st.side][1]

    def move_alone(robot, st, dsg, opts, rng, cons, q_from, q_to, **kwargs):
        t = trajectory.sample_times(opts.excite_s, opts.rate_hz)
        return M.minimum_jerk_move(q_from, q_to, opts.excite_s, t)[0], excitation.ExciteReport(
            st.side, "the move alone", 0, np.zeros(1), "fine")

    monkeypatch.setattr(schedule, "posture_pool", pool)
    monkeypatch.setattr(schedule, "next_posture", lambda *a: blocks.append((a[1].side, a[-1])) or real_next(*a))
    monkeypatch.setattr(schedule, "excite", move_alone)
    opts = options.PlanOptions(duration_s=60.0, refine_passes=0, candidates=10)
    schedule.plan(dyros, opts, workers=1)  # (in this process: what the patched functions record stays here)
    for side in ("left", "right"):
        mine = [b for s, b in blocks if s == side]
        n, drawn = pools[side]
        assert len(mine) >= 2 and n == opts.candidates * len(mine) < opts.pool
        assert all(b.shape[0] == opts.candidates for b in mine)
        np.testing.assert_array_equal(np.vstack(mine), drawn)  # consecutive, disjoint blocks of the pool
    for name in ("candidates", "pool"):  # no posture to choose from: one line naming the option
        with pytest.raises(InputError, match=f"plan option {name} is 0; give a positive number of postures"):
            options.PlanOptions(**{name: 0})
    short = np.arange(15.0).reshape(5, 3)  # a pool short of feasible postures: the whole of it
    np.testing.assert_array_equal(schedule.candidate_block(short, 0, 4), short[:4])
    np.testing.assert_array_equal(schedule.candidate_block(short, 1, 4), short)


def test_each_round_of_stances_knows_the_rounds_before_and_not_the_other_foot_of_its_own(dyros, monkeypatch):
    """A 60 s plan of four 15 s stances (left, right, left, right) drafts them in two rounds of one per foot: the
    first phase of each foot in the first round knows no phase, and in the second round exactly the four phases
    of the first (the information each excitation phase was planned against, recorded; its excitation the move
    alone here, in this process)."""
    calls = []

    def move_alone(robot, st, dsg, opts, rng, cons, q_from, q_to, **kwargs):
        t = trajectory.sample_times(opts.excite_s, opts.rate_hz)
        q = M.minimum_jerk_move(q_from, q_to, opts.excite_s, t)[0]
        calls.append((st.side, dsg.F.copy(), q))
        return q, excitation.ExciteReport(st.side, "the move alone", 0, np.zeros(1), "fine")

    monkeypatch.setattr(schedule, "excite", move_alone)
    opts = options.PlanOptions(duration_s=60.0, stance_s=15.0, refine_passes=0, candidates=5)
    p = schedule.plan(dyros, opts, workers=1)
    assert [c[0] for c in calls] == ["left"] * 2 + ["right"] * 2 + ["left"] * 2 + ["right"] * 2
    assert [ph.side for ph in p.summary.phases] == ["left"] * 2 + ["right"] * 2 + ["left"] * 2 + ["right"] * 2

    def information(side, q):
        dsg = empty_design(dyros, opts, n=10)
        excitation.add_segment(dsg, dyros, q, side, opts)
        return dsg.F

    F0 = calls[0][1]  # every lift and lowering of the plan
    np.testing.assert_array_equal(calls[2][1], F0)  # the first round's right stance: none of the left's phases
    first_round = sum(information(side, q) for side, _, q in calls[:4])
    for i in (4, 6):
        np.testing.assert_allclose(calls[i][1] - F0, first_round, rtol=1e-9, atol=1e-9 * np.abs(first_round).max())
    np.testing.assert_allclose(calls[5][1] - calls[4][1], information("left", calls[4][2]), rtol=1e-9,
                               atol=1e-9 * np.abs(first_round).max())


def test_a_phase_that_breaks_a_bound_between_samples_is_planned_again_with_wide_margins(dyros, monkeypatch):
    """The speeds and accelerations are bounded at the samples with a margin of a few % (the phase's top
    frequency times the samples' spacing, :func:`poecal.planning.trajectory.sampled_rate_margin`); the written phase is
    checked at its own rate, and one that breaks a bound there is planned again with the margins widened. With
    the samples' bounds set 20 % above the true ones, the fine plan breaks them and the wide one keeps them."""
    opts = options.PlanOptions(excite_s=3.0, candidates=10, pool=100)
    st, cons, dsg, target, rng = left_phase_ends(dyros, opts, seed=5)
    q, rep = excitation.excite(dyros, st, dsg, opts, np.random.default_rng(0), cons, st.up, target)
    assert rep.margins == "fine" and trajectory.linear_excess(dyros, q, opts) == 0.0
    speed = np.abs(np.diff(q, axis=0)).max() * opts.rate_hz
    assert speed > opts.velocity_rad_s / options.SAMPLED_MARGIN  # faster than the wide margins allow
    checked = []
    real = trajectory.linear_excess
    monkeypatch.setattr(excitation, "linear_excess", lambda *a: checked.append(real(*a)) or checked[-1])
    monkeypatch.setattr(constraints, "sampled_rate_margin", lambda *a: 1 / 1.2)
    q, rep = excitation.excite(dyros, st, dsg, opts, np.random.default_rng(0), cons, st.up, target)
    assert checked[0] > 0.05 and rep.margins == "wide" and real(dyros, q, opts) == 0.0


def test_a_travelling_phase_ipopt_cannot_solve_falls_back_to_the_move_alone(dyros, monkeypatch):
    """IPOPT can end infeasible even from a feasible start: the phase is then the checked move by itself."""
    opts = options.PlanOptions(excite_s=3.0, candidates=10, pool=100)
    st, cons, dsg, target, rng = left_phase_ends(dyros, opts, seed=5)

    class Failing:  # an IPOPT that ends far outside the bounds
        def __init__(self, *args, **kwargs):
            pass

        def __call__(self, x0, lbg, ubg):
            ubg, lbg = np.asarray(ubg), np.asarray(lbg)
            return {"x": x0 + 10.0, "f": 0.0, "g": np.where(np.isfinite(ubg), ubg + 1.0, lbg - 1.0)}

        def stats(self):
            return {"success": False, "return_status": "Infeasible_Problem_Detected", "iter_count": 3}

    monkeypatch.setattr(excitation.cs, "nlpsol", Failing)
    q, rep = excitation.excite(dyros, st, dsg, opts, rng, cons, st.up, target)
    assert rep.ipopt.startswith("the move alone")
    t = np.arange(q.shape[0]) / opts.rate_hz
    np.testing.assert_allclose(q, motion.minimum_jerk_move(st.up, target, opts.excite_s, t)[0], atol=1e-12)
    with pytest.raises(SolveError, match="no feasible excitation"):  # a phase at rest has no move to fall back to
        excitation.excite(dyros, st, dsg, opts, rng, cons, st.up, st.up)


def test_a_phase_never_asks_a_joint_for_more_speed_than_its_urdf_declares(tmp_path):
    """A URDF ``<limit velocity>`` below the plan's speed bound (0.3 rad/s on the support knee and hip pitch)
    bounds those joints, in the move to a far posture and in the excitation around it."""
    import shutil

    folder = tmp_path / "slow"
    shutil.copytree(DYROS_DIR, folder)
    text = (folder / "nominal.urdf").read_text()
    slow = ("L_KneePitch", "L_HipPitch")
    for j in slow:
        text = re.sub(rf'(<joint name="{j}".*?velocity=")[^"]*(")', r"\g<1>0.3\g<2>", text, count=1, flags=re.S)
    (folder / "nominal.urdf").write_text(text)
    robot = Robot.load(RobotSpec.from_dir(folder))
    reference = ydf(folder / "nominal.urdf")  # the URDF's limits read by yourdfpy
    names = robot.joint_names
    np.testing.assert_array_equal(robot.velocity_limits(), [reference.joint_map[j].limit.velocity for j in names])
    assert [j for j in names if robot.velocity_limits([j])[0] == 0.3] == list(slow)
    opts = options.PlanOptions(excite_s=4.0, candidates=10, pool=100)
    np.testing.assert_array_equal(trajectory.speed_bounds(robot, names, opts), [0.3 if j in slow else 1.0 for j in names])
    said = []  # the capped joints are named up front (here in a plan too short to go on)
    with pytest.raises(InputError, match="cannot hold an excitation phase"):
        schedule.plan(robot, options.PlanOptions(duration_s=1.0), said.append)
    assert any(m.endswith("below --velocity 1: L_KneePitch 0.3, L_HipPitch 0.3") for m in said), said
    with pytest.raises(InputError, match="refine_passes is True; give 0 or more passes"):
        options.PlanOptions(refine_passes=True)
    for bad in (0, 2.5, True):
        with pytest.raises(InputError, match=f"draft_iterations is {bad!r}; give a positive number of iterations"):
            options.PlanOptions(draft_iterations=bad)
    for name, bad, says in (("swing_height", "a", "give a finite number"), ("swing_height", None, "give a finite"),
                            ("limit_margin_rad", "0.05", "give a finite number"), ("duration_s", "60", "positive"),
                            ("duration_s", True, "positive"), ("swing_height", 3.0, "at most 2")):
        with pytest.raises(InputError, match=says):  # an API argument of the wrong kind: InputError, not TypeError
            options.PlanOptions(**{name: bad})
    st, cons, dsg, target, rng = left_phase_ends(robot, opts, seed=2)
    q, _ = excitation.excite(robot, st, dsg, opts, rng, cons, st.up, target)
    q = np.vstack([q, target])
    phase = M.Motion(np.arange(len(q)) / opts.rate_hz, names, q, np.full(len(q), "left"))
    speed = np.abs(np.diff(q, axis=0)).max(axis=0) * opts.rate_hz
    c = M.check(robot, phase, opts.feet)
    assert c["velocity_urdf_share_max"] <= 1.0 and c["velocity_max"] <= opts.velocity_rad_s
    for j in slow:
        assert 0.1 < speed[names.index(j)] <= 0.3  # moving, within the URDF's limit
    assert speed.max() > 0.5  # the other joints keep the plan's own bound


def test_a_phase_on_one_foot_is_judged_by_what_that_chain_can_lower(dyros):
    """The left support chain sees the left leg and the camera mount, never the right leg (nor the first link,
    invisible to relative poses); so a left phase's design ignores how well the right leg is known already: the
    same phase whether the right leg is unknown or known (only the shared camera mount couples them)."""
    chain = dyros.model.chains["left"]
    names = np.array(dyros.model.param_names)
    seen = excitation.seen_by(chain, dyros.limits(chain.joint_names), residual.weights(*options.PAPER_NOISE))
    assert {n.split(".")[0] for n in names[seen]} == {"camera_mount", *chain.joint_names}
    # every parameter of the camera mount and of the links after the ankle pitch; of the ankle roll's, not the
    # two a rotation about or a translation along its own axis (x) would change: the first link's
    unseen = [n for n in names if n.startswith("L_") and n not in names[seen]]
    assert unseen == [f"L_Sole_joint.{c}" for c in ("wx", "wy", "wz", "vx", "vy", "vz")] + ["L_AnkleRoll.wx",
                                                                                             "L_AnkleRoll.vx"]
    assert seen.sum() == 6 + 5 * 6 + 4 and not any(n.startswith("R_") for n in names[seen])
    opts = options.PlanOptions(excite_s=3.0)
    st = postures.stance_postures(dyros, opts)[0]["left"]
    cons = constraints.constraint_functions(dyros, "left", opts)
    S = design.random_sensitivity(dyros.model, {k: dyros.limits(c.joint_names) for k, c in
                                                 dyros.model.chains.items()}, n=50)
    pv = design.prior_variance(dyros.model.param_names, *opts.prior)
    F_right = np.zeros((len(names),) * 2)
    right = np.array([n.startswith("R_") for n in names])
    F_right[right, right] = 1e6 / pv[right]  # the right leg known to a thousandth of its prior std
    phases = []
    for F in (np.zeros_like(F_right), F_right):
        dsg = design.Design(S, pv, residual.weights(*opts.noise), F)
        q, _ = excitation.excite(dyros, st, dsg, opts, np.random.default_rng(0), cons)
        phases.append(q)
    assert np.ptp(phases[0], axis=0).max() > 0.2  # a motion
    # each phase judged by both objectives: the one designed ignoring the right leg is as good where it is known,
    # and the other way round (IPOPT's path between equal optima depends on the BLAS build, so the two
    # trajectories themselves need not be the same to the hundredth of a radian)
    for F in (np.zeros_like(F_right), F_right):
        before = design.Design(S, pv, residual.weights(*opts.noise), F).criterion()
        after = []
        for q in phases:
            d = design.Design(S, pv, residual.weights(*opts.noise), F.copy())
            excitation.add_segment(d, dyros, q, "left", opts)
            after.append(d.criterion())
        gain = before - np.array(after)
        # measured: gains 0.5359 and 0.5340 under either objective (0.35 % apart)
        assert gain.min() > 0 and abs(gain[0] - gain[1]) < 0.02 * gain.max(), (before, after)


def g1_with_ankle_roll_limit(tmp_path, limit_rad: float) -> Path:
    """A folder with Unitree G1's robot setup whose URDF has both ankle rolls limited to +-``limit_rad``."""
    spec_dir = datasets.root() / "g1"
    meta = json.loads((spec_dir / "robot.json").read_text())
    text = datasets.robot_spec("g1").urdf.read_text()
    for side in ("left", "right"):
        head = f'<joint name="{side}_ankle_roll_joint"'
        i = text.index(head)
        j = text.index("/>", text.index("<limit", i))
        text = text[:i] + re.sub(r'lower="[^"]*" upper="[^"]*"', f'lower="{-limit_rad}" upper="{limit_rad}"',
                                 text[i:j]) + text[j:]
    folder = tmp_path / "g1_stiff_ankles"
    folder.mkdir()
    (folder / "g1.urdf").write_text(text)
    (folder / "robot.json").write_text(json.dumps({**meta, "urdf": "g1.urdf"}))
    return folder


def test_a_stance_rolls_the_pelvis_where_an_upright_one_is_beyond_the_joint_limits():
    """The planner's stance puts the centre of mass over the support sole. Unitree G1's hips sit 0.12 m out on
    0.73 m legs: upright, the lifted foot held flat asks 0.271 rad of its swing ankle roll (limits +-0.262), so
    its pelvis rolls toward the support sole (0.25 rad) until every joint keeps the phases' wide margin; robots
    whose upright stance keeps it (DYROS-JET, TALOS, JVRC-1) stand upright as before."""
    from poecal.planning.options import SAMPLED_MARGIN

    opts = options.PlanOptions(duration_s=15)
    for name in ("g1", "dyros_jet", "talos", "jvrc1"):
        robot = Robot.load(datasets.robot_spec(name))
        stances, _, feet = postures.stance_postures(robot, opts)
        lim = robot.limits(robot.joint_names)
        for side, st in stances.items():
            R = st.T_world_pelvis[:3, :3]
            roll = np.arctan2(R[2, 1], R[2, 2])
            margin = min(float(np.min(np.minimum(q - lim[:, 0], lim[:, 1] - q))) for q in (st.up, st.down))
            assert margin >= SAMPLED_MARGIN * opts.limit_margin_rad, (name, side, margin)
            com = postures.com_world(robot, st.up, side, feet[side])
            np.testing.assert_allclose(com[:2], feet[side][:2, 3], atol=2e-5)  # over the support sole
            if name == "g1":  # rolled toward the support sole: its side of the pelvis down
                assert roll == pytest.approx(-0.25 if side == "left" else 0.25, abs=1e-12), roll
            else:
                assert roll == 0.0 and np.allclose(R, np.eye(3)), (name, side)
    g1 = Robot.load(datasets.robot_spec("g1"))
    _, neutral, feet = postures.stance_postures(g1, opts)
    q0 = {s: neutral[[g1.joint_names.index(j) for j in g1.legs.chains[s].joint_names]] for s in feet}
    with pytest.raises(InputError, match="right_ankle_roll_joint' to 0.271 rad"):  # upright
        postures.stance_at(g1, opts, "left", feet, opts.crouch * postures.footprints(g1)[1], q0, 0.0)


def test_unitree_g1_is_planned_within_its_limits_its_balance_and_the_swing_height():
    """Unitree G1 (its pelvis rolled on one foot: its upright stance is beyond its ankle rolls' limits) gets a
    16 s plan whose own checks keep every bound: the joint limits' margin, the bodies' ZMP and the centre of mass
    inside the sole by the balance margin, the swing sole above the ground and at most ``swing_height`` of the
    leg's height up (the unbounded planner swung G1's free foot 1.2 m up in a 60 s plan), the joints' torques
    within their share of the URDF efforts."""
    g1 = Robot.load(datasets.robot_spec("g1"))
    opts = options.PlanOptions(duration_s=16.0)  # with the 3 cm balance margin its transfers take 3.2 s
    p = schedule.plan(g1, opts)
    c = p.summary.to_json()["checks"]
    assert c["limit_margin_min"] >= opts.limit_margin_rad - 1e-6
    assert c["zmp_margin_min_m"] >= opts.feet.com_margin_m - 1e-6 and c["com_margin_min_m"] >= opts.feet.com_margin_m
    top = opts.swing_height * postures.footprints(g1)[1]
    assert c["swing_clearance_min_m"] >= -1e-9 and c["swing_height_max_m"] <= top + 0.01
    assert c["velocity_max"] <= opts.velocity_rad_s + 1e-6
    assert 0.1 < c["effort_share_max"] <= 1.05 * opts.effort_share  # its 35 N m ankles: a 60 s plan asked 1.01x
    assert set(p.motion.support) == {"double", "left", "right"}


def test_a_robot_whose_stance_the_planner_cannot_pose_is_one_line_naming_the_joint(tmp_path):
    """Unitree G1 with its ankle rolls limited to +-0.1 rad: no pelvis roll the planner tries carries it over one
    sole; it says so in one line, naming the joint and its limits, and nothing is written (it used to pass on
    the walking simulator's advice to "change the gait", which poecal plan has no option for)."""
    robot = g1_with_ankle_roll_limit(tmp_path, 0.1)
    r = run_cli("plan", "--robot", robot, "--duration", "15", "--out", tmp_path / "p")
    assert one_line_error(r) and "stance on the left sole" in r.stderr and "rolled by up to 0.40 rad" in r.stderr
    assert re.search(r"joint '(left|right)_ankle_roll_joint' to -?0\.\d+ rad, outside its limits \[-0\.100, 0\.100\]",
                     r.stderr), r.stderr
    assert "gait" not in r.stderr and not (tmp_path / "p").exists()

def test_the_best_feasible_iterate_is_the_lowest_objective_within_the_bounds():
    """IPOPT's iterates can leave a constraint and come back; :class:`excitation.BestFeasible` keeps, of the
    iterates it sees, the one of lowest objective that keeps every constraint within FEASIBLE_TOL: on
    min (x - 2)^2 + (y - 1)^2 with x^2 + y^2 <= 1 from the origin (its fourth iterate outside the disc), against every iterate recorded."""
    x = cs.MX.sym("x", 2)
    lbg, ubg = np.array([-np.inf]), np.array([1.0])
    best = excitation.BestFeasible(2, lbg, ubg)
    seen = []

    class Recorder(excitation.BestFeasible):
        def eval(self, arg):
            seen.append((float(arg[1]), np.array(arg[0].nonzeros()), float(arg[2])))
            return best.eval(arg)

    rec = Recorder(2, lbg, ubg)
    solver = cs.nlpsol("toy", "ipopt", {"x": x, "f": (x[0] - 2) ** 2 + (x[1] - 1) ** 2, "g": cs.sumsqr(x)},
                       {**excitation.IPOPT_OPTIONS, "ipopt.max_iter": 8, "iteration_callback": rec})
    solver(x0=[0.0, 0.0], lbg=lbg, ubg=ubg)
    feasible = [(f, xv) for f, xv, g in seen if g <= 1.0 + excitation.FEASIBLE_TOL]
    assert len(seen) > len(feasible) > 0  # some iterates outside the disc, some inside
    f_best, x_best = min(feasible, key=lambda t: t[0])
    assert best.best[0] == f_best and np.array_equal(best.best[1], x_best)
    assert np.sum(best.best[1] ** 2) <= 1.0 + excitation.FEASIBLE_TOL
