"""A support sole that moves with its load: the derivatives of the moving sole's residual (against central
differences), a walk whose soles move by a known linear function of a wrench (the matrix and the legs recovered),
and what the model does on a physics walk (MuJoCo: explained, and still refused)."""

import json

import numpy as np
import pytest

from helpers import PAPER_SIGMA, held_out_errors, one_line_error, run_cli, walk

from poecal import simulate as S
from poecal.errors import InputError
from poecal.estimation import solve
from poecal.estimation.problem import Observations, Problem, contact_names
from poecal.geometry import lie


def smooth_load(rng):
    """A unitless load that changes as a stance's does, ``t_s (N,) -> (N, 6)``: three sines per component
    (0.5-2 Hz)."""
    f = rng.uniform(0.5, 2.0, (3, 6))
    phase = rng.uniform(0, 2 * np.pi, (3, 6))
    amp = rng.uniform(0.1, 0.3, (3, 6))
    return lambda t_s: (amp[None] * np.sin(2 * np.pi * f[None] * np.asarray(t_s)[:, None, None] + phase[None])).sum(1)


def moved(sim, rng, K_true):
    """The walk's pairs with each sole moving by ``K_true (w_b - w_a)`` between the frames (the actual chain's
    ``g_a^-1 exp(delta) g_b``, the walk's own odometry noise kept), ``w`` a smooth load per foot: the
    observations on moving soles, and the same pairs as fixed-sole observations."""
    prep = walk(sim)
    load = {}
    pairs = {}
    for foot, (qa, qb, dg) in prep.observations.pairs.items():
        t = prep.walking.pairs.of_foot(foot)
        w = smooth_load(rng)
        dw = w(t.t_b_s) - w(t.t_a_s)
        chain = prep.model.chains[foot]
        M = np.asarray(lie.adjoint(np.linalg.inv(chain.fk(qb).reshape(-1, 4, 4)))).reshape(-1, 6, 6)  # nominal
        load[foot] = (dw, M)
        g_a = chain.fk(qa, sim.actual).reshape(-1, 4, 4)  # the truth: through the actual chain
        Ad = np.asarray(lie.adjoint(np.linalg.inv(g_a))).reshape(-1, 6, 6)
        u = np.einsum("nij,nj->ni", Ad, dw @ K_true[foot].T)
        pairs[foot] = (qa, qb, np.asarray(lie.exp(u)).reshape(-1, 4, 4) @ dg)  # g_a^-1 exp(d) g_a g_a^-1 g_b
    obs = Observations(pairs, prep.observations.weights)
    return prep, obs.with_contact(load), obs


def test_the_moving_soles_columns_are_the_derivatives_of_the_cost(dyros):
    """The cost's gradient from the linearisation against central differences, for the soles' matrices and the
    links alike (the sole's motion enters the camera's through the nominal chain: the links do not move it)."""
    sim = S.simulate(dyros, S.Gait(duration_s=4.0), S.Noise.preset("paper"), seed=3)
    rng = np.random.default_rng(0)
    K = {f: rng.normal(0, 0.01, (6, 6)) for f in ("left", "right")}
    prep, obs, _ = moved(sim, rng, K)
    prob = Problem.build(dyros.model, obs, **PAPER_SIGMA)
    P = dyros.model.n_params
    assert prob.names[P:P + 36] == contact_names("left") and len(prob.names) == P + 72
    p = np.r_[dyros.model.nominal + rng.normal(0, 1e-3, P), 0.8 * K["left"].ravel(), 1.2 * K["right"].ravel()]
    g = prob.linearise(p, prob.workspace()).gradient
    h = 1e-6
    fd = np.zeros_like(p)
    for k in range(len(p)):
        e = np.zeros_like(p)
        e[k] = h
        fd[k] = (prob.cost(p + e, prob.workspace()) - prob.cost(p - e, prob.workspace())) / (2 * h)
    np.testing.assert_allclose(g[P:], fd[P:], rtol=1e-5, atol=1e-6 * np.abs(fd[P:]).max())
    np.testing.assert_allclose(g[:P], fd[:P], rtol=1e-4, atol=1e-6 * np.abs(fd[:P]).max())


def test_soles_moving_with_a_known_load_are_recovered_with_the_legs(dyros):
    """A walk whose soles move by a known linear function of a smooth load (about 1 mrad between frames): the
    fixed-sole fit swallows that into the legs; the moving-sole fit recovers each foot's matrix and calibrates
    the legs nearly as well as the same walk without the soles' motion."""
    sim = S.simulate(dyros, S.Gait(duration_s=15.0), S.Noise.preset("paper"), seed=1)
    rng = np.random.default_rng(5)
    K = {f: rng.normal(0, 0.01, (6, 6)) for f in ("left", "right")}
    prep, obs, rigid_obs = moved(sim, rng, K)
    settings = solve.Settings(**PAPER_SIGMA)
    plain = solve.fit(dyros.model, prep.observations, settings)
    fixed = solve.fit(dyros.model, rigid_obs, settings)
    moving = solve.fit(dyros.model, obs, settings)
    P = dyros.model.n_params
    delta = {f: obs.contact[f][0] @ K[f].T for f in K}
    assert 0.5e-3 < np.median(np.linalg.norm(delta["left"][:, :3], axis=1)) < 3e-3  # ~1 mrad a pair
    err = {k: held_out_errors(dyros, r.params[:P]).mean() for k, r in (("plain", plain), ("fixed", fixed),
                                                                         ("moving", moving))}
    # measured: the walk without the soles' motion 0.160 mm, fixed soles 8.48 mm, moving ones 0.199 mm (72
    # parameters more); residuals 1.01x / 25x / 1.01x the noise
    assert err["moving"] < 1.5 * err["plain"] and err["fixed"] > 20 * err["plain"], err
    assert moving.sigma_scale < 1.3 and fixed.sigma_scale > 3, (moving.sigma_scale, fixed.sigma_scale)
    for k, f in enumerate(("left", "right")):
        got = moving.params[P + 36 * k:P + 36 * (k + 1)].reshape(6, 6)
        # what the load moves (its span), within 10 % of its size
        print(f, np.linalg.norm(got - K[f]) / np.linalg.norm(K[f]))
        assert np.linalg.norm(got - K[f]) < 0.1 * np.linalg.norm(K[f]), (f, np.linalg.norm(got - K[f]))


def test_a_moving_sole_needs_relative_pairs_and_its_chains_regressors(dyros):
    sim = S.simulate(dyros, S.Gait(duration_s=4.0), S.Noise.preset("paper"), seed=3)
    prep = walk(sim)
    n = prep.observations.counts["left"]
    with pytest.raises(InputError, match="contact regressors of shape"):
        prep.observations.with_contact({"left": (np.zeros((n, 6)), np.zeros((n, 6)))})
    with pytest.raises(InputError, match="which has no pairs"):
        prep.observations.with_contact({"arm": (np.zeros((n, 6)), np.zeros((n, 6, 6)))})
    with pytest.raises(InputError, match="NaN or inf"):
        prep.observations.with_contact({"left": (np.full((n, 6), np.nan), np.zeros((n, 6, 6)))})
    anchored = walk(sim, strategy="anchored", odometry="pose").observations
    m = anchored.counts["left"]
    with pytest.raises(InputError, match="modelled on relative pairs"):
        Problem.build(dyros.model, anchored.with_contact({"left": (np.zeros((m, 6)), np.zeros((m, 6, 6)))}),
                      **PAPER_SIGMA)


@pytest.fixture(scope="module")
def physics_walk(tmp_path_factory):
    """``poecal simulate --engine mujoco``: 6 s of the default circle walk of a deformed TALOS."""
    pytest.importorskip("mujoco")
    out = tmp_path_factory.mktemp("physics") / "walk"
    r = run_cli("simulate", "--robot", "talos", "--engine", "mujoco", "--duration", 6, "--actual", "random",
                "--out", out)
    assert r.returncode == 0, r.stderr
    return out


def test_on_a_physics_walk_the_soles_motion_is_explained_and_the_legs_still_refused(physics_walk, tmp_path):
    """MuJoCo's soles turn by tens of mrad under the load: moving with their measured wrench, the residuals fall
    from several times the noise to near it, and held-out phases are predicted better; the legs that go with it
    are still far from a bent robot's: still a misfit, which names the moving soles."""
    out = physics_walk
    setup = ["--robot", "talos", "--joints", out / "joints.csv", "--poses", out / "camera.tum", "--contacts",
             "left_sole_force_z_n", "right_sole_force_z_n", "--contact-threshold", 30, "--compliance", "off"]
    r = run_cli("calibrate", *setup, "--wrenches", out / "foot_wrenches.csv", "--out", tmp_path / "kept",
                "--accept-misfit")
    assert r.returncode == 0, r.stderr
    # the misfit (refused without --accept-misfit, as test_physics.py checks) says what the soles' model did
    misfit = next(ln for ln in r.stderr.splitlines() if "contradict the model" in ln)
    assert "with the soles moving with their wrenches, kept by cross-validation" in misfit, misfit
    s = json.loads((tmp_path / "kept" / "summary.json").read_text())
    c = s["contact"]
    assert c["mode"] == "auto" and c["kept"], c
    # measured: held out 1.49 -> 0.62 mm, residuals 7.0x -> 1.7x the noise
    assert c["cross_validated_mm"]["moving"] < 0.8 * c["cross_validated_mm"]["fixed"], c
    assert s["sigma_scale"] < 0.5 * c["fixed_sole_sigma_scale"], (s["sigma_scale"], c)
    assert np.shape(c["matrix"]["left"]) == (6, 6) and np.isfinite(np.array(c["std"]["left"])).all()
    # what is left: MuJoCo's soles moved in every phase, so all of it is there; the walk's own noise level counts
    # the soles' frame-to-frame rocking (measured 0.61 mm per increment against the paper's 0.115 mm)
    left = s["remaining"]
    assert left["by_cause"][0]["share"] > 0.9 and left["noise_trans_mm"] > 3 * 0.2 / np.sqrt(3), left
    page = (tmp_path / "kept" / "report.html").read_text()
    assert "<th>moving soles</th><td>each sole moves with its measured wrench" in page
    r = run_cli("validate", "--result", tmp_path / "kept", "--joints", out / "joints.csv", "--poses",
                out / "camera.tum", "--out", tmp_path / "val")
    assert r.returncode == 0 and "validation does not apply: the calibrated links predict the walk on fixed soles" \
        in r.stderr, r.stderr


def test_contact_options_that_cannot_work_are_one_line(tmp_path):
    sim = tmp_path / "sim"
    assert run_cli("simulate", "--robot", "dyros_jet", "--duration", 3, "--out", sim).returncode == 0
    base = ["--robot", "dyros_jet", "--joints", sim / "joints.csv", "--poses", sim / "camera.tum", "--no-report"]
    r = run_cli("calibrate", *base, "--contact", "on", "--out", tmp_path / "a")
    assert one_line_error(r) and "--contact on moves the soles with their measured wrenches" in r.stderr, r.stderr
    with pytest.raises(InputError, match="contact 'sideways': use off, on, auto"):
        from poecal.datasets import robot_spec
        from poecal.estimation.pipeline import Inputs

        Inputs(robot_spec("dyros_jet"), sim / "joints.csv", sim / "camera.tum", contact="sideways")
    assert not (tmp_path / "a").exists()
    from poecal.estimation import contact

    with pytest.raises(InputError, match="contact 'sometimes': use off, on, auto"):
        contact.fit(None, None, solve.Settings(), "sometimes", None)
    wrenches = tmp_path / "w.csv"  # refused before the file is read or anything fitted
    r = run_cli("calibrate", *base, "--contact", "on", "--wrenches", wrenches, "--pairs", "anchored", "--odometry",
                "pose", "--out", tmp_path / "b")
    assert one_line_error(r) and "models the sole's motion between the frames of relative pairs" in r.stderr, r.stderr
    assert "gn:" not in r.stderr and not (tmp_path / "b").exists()
