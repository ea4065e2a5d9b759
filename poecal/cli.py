"""poecal's command line: argument parsing only; the work is done by the library."""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy loads: threaded BLAS is far slower on these small matrices

import argparse  # noqa: E402
import sys  # noqa: E402

from . import __version__  # noqa: E402
from .errors import PoecalError  # noqa: E402


def _parse_freeze(items):
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name] = float(value)
        except ValueError:
            raise PoecalError(f"--freeze {item!r}: expected JOINT=VALUE (radians or metres)") from None
    return out


def _parse_clock_offset(text: str) -> tuple[float, bool]:
    """'0.03' -> (0.03, False): a known lag; 'auto' -> (0.0, True): estimate it."""
    if text.strip().lower() == "auto":
        return 0.0, True
    try:
        return float(text), False
    except ValueError:
        raise PoecalError(f"--clock-offset {text!r}: give the camera clock's lag in seconds (e.g. 0.03) or auto") \
            from None


_LENGTH = {"mm": 1e-3, "m": 1.0, "cm": 1e-2}
_ANGLE = {"mrad": 1e-3, "rad": 1.0, "deg": 3.141592653589793 / 180}


def parse_tolerance(text: str, option: str) -> tuple[float, float]:
    """'10mm,20mrad' -> (0.01 m, 0.02 rad); units mm, cm, m and mrad, rad, deg, in either order."""
    trans = rot = None
    for tok in text.replace(" ", "").split(","):
        for unit in sorted({**_LENGTH, **_ANGLE}, key=len, reverse=True):
            if tok.endswith(unit):
                try:
                    v = float(tok[: -len(unit)])
                except ValueError:
                    break
                if unit in _ANGLE:
                    rot = v * _ANGLE[unit]
                else:
                    trans = v * _LENGTH[unit]
                break
        else:
            raise PoecalError(f"{option} {text!r}: cannot read {tok!r}; write e.g. {option} 10mm,20mrad")
    if trans is None or rot is None or trans <= 0 or rot <= 0:
        raise PoecalError(f"{option} {text!r}: give a positive length and angle, e.g. {option} 10mm,20mrad")
    return trans, rot


def cmd_calibrate(args) -> int:
    """Calibrate the legs and camera mount from walking logs."""
    from pathlib import Path

    from . import calibrate, solve

    clock_offset_s, estimate = _parse_clock_offset(args.clock_offset)
    if not args.clock_offset_search > 0:
        raise PoecalError(f"--clock-offset-search {args.clock_offset_search}: give a positive time in seconds")
    inputs = calibrate.Inputs(
        urdf=Path(args.urdf), joints=Path(args.joints), poses=Path(args.poses), left_foot=args.left_foot,
        right_foot=args.right_foot, camera=args.camera, pelvis=args.pelvis, freeze=_parse_freeze(args.freeze),
        epsilon_m=args.epsilon, strategy=args.pairs, max_span_s=args.max_span, interpolation=args.interpolation,
        bandwidth_s=args.bandwidth, clock_offset_s=clock_offset_s,
        clock_offset_search_s=args.clock_offset_search if estimate else None,
        contacts=tuple(args.contacts) if args.contacts else None, contact_threshold=args.contact_threshold,
        odometry=args.odometry)
    noise = parse_tolerance(args.noise_std, "--noise-std")
    settings = solve.Settings(
        solver=args.solver, sigma_rot_rad=noise[1], sigma_trans_m=noise[0],
        bounds=parse_tolerance(args.bounds, "--bounds") if args.bounds else None,
        prior=parse_tolerance(args.prior, "--prior") if args.prior else None, loss=args.loss,
        max_std=args.max_std * 1e-3, damping_matrix=args.damping)
    summ = calibrate.run(inputs, settings, args.out, progress=lambda m: print(f"  {m}", file=sys.stderr))
    print_summary(summ, args.out)
    return 0


def print_summary(summ: dict, out) -> None:
    print(f"pairs            left {summ['pairs']['left']}, right {summ['pairs']['right']}")
    print(f"identified       {summ['rank']} of {summ['parameters']} parameter directions "
          f"(structural rank {summ['structural_rank']}, condition {summ['condition_number']:.3g})")
    print(f"unidentified     {summ['unidentifiable_structural']} structural, {summ['unidentifiable_weak']} "
          f"weakly excited by this walk (kept at nominal; names in summary.json)")
    print(f"rms error        position {summ['rms_err_pos_mm_before']:.4g} -> {summ['rms_err_pos_mm_after']:.4g} mm, "
          f"orientation {summ['rms_err_rot_mrad_before']:.4g} -> {summ['rms_err_rot_mrad_after']:.4g} mrad")
    clock = summ.get("clock_offset") or {}
    if clock.get("estimated"):
        print(f"clock offset     camera lags {clock['offset_s'] * 1e3:.2f} +- {clock['std_s'] * 1e3:.2f} ms "
              "(estimated; profile in clock_offset.parquet)")
    print(f"solver           {summ['solver']}: {summ['solver_status']} after {summ['iterations']} iterations, "
          f"{summ['solve_time_s']:.2f} s (the whole job {summ['wall_time_s']:.2f} s)")
    print(f"wrote            {out}/calibrated.urdf and the result tables")


def cmd_demo(args) -> int:
    """The paper's experiment end to end on the shipped DYROS-JET model."""
    from . import demo

    summ = demo.run(args.out, duration_s=args.duration, seed=args.seed, solver=args.solver,
                    progress=lambda m: print(f"  {m}", file=sys.stderr))
    print_summary(summ, args.out)
    print(f"{'relative position error':26s} {'nominal':>10s} {'calibrated':>11s}")
    for k, v in summ["evaluation"].items():
        print(f"  {k:24s} {v['nominal_mm']:8.3f} mm {v['calibrated_mm']:8.3f} mm")
    print(f"report           {args.out}/report.html (total {summ['wall_time_s']:.1f} s)")
    return 0


def cmd_report(args) -> int:
    from . import report

    print(f"wrote {report.render(args.dir)}")
    return 0


def cmd_study_run(args) -> int:
    from . import study

    spec = study.load(args.study)
    n_total = len(study.trials(spec))
    ran = study.run(spec, args.out, workers=args.workers, scheduler=args.scheduler, progress=not args.quiet)
    print(f"study {spec['name']}: {ran} trial(s) run now, {n_total - ran} already finished; results in {args.out}")
    return 0


def cmd_study_summarize(args) -> int:
    from . import study

    table = study.summarize(args.dir, plot=not args.no_plots)
    wanted = ["heldout_err_pos_mm_calibrated", "heldout_err_pos_mm_nominal", "heldout_pred_std_pos_mm",
              "random_err_pos_mm_calibrated", "random_err_pos_mm_nominal", "rank", "condition_number",
              "solve_time_s"]
    factors = [c for c in table.columns if not c.endswith(("_median", "_iqr")) and c not in ("trials", "failed")]
    show = factors + ["trials", "failed"] + [f"{m}_median" for m in wanted if f"{m}_median" in table.columns]
    renamed = table[show].rename(columns=lambda c: c.replace("_median", "").replace("_err_pos_mm", "_mm")
                                 .replace("_calibrated", "_cal").replace("_nominal", "_nom")
                                 .replace("heldout_pred_std_pos_mm", "heldout_pred_std_mm"))
    print(study.format_table(renamed))
    print("(medians over the trials; interquartile ranges and more columns in the CSV)")
    print(f"wrote {args.dir}/_summary/summary.csv" + ("" if args.no_plots else " and effect_*.png"))
    return 0


def cmd_codegen(args) -> int:
    from . import codegen

    model = codegen.load_result(args.result)
    written = codegen.generate(model, args.out, prefix=args.prefix)
    print(f"wrote {len(written)} files to {args.out}: " + ", ".join(p.name for p in written))
    print(f"build: make -C {args.out} && {args.out}/example")
    return 0


def cmd_chain(args) -> int:
    """Print the local-POE chain between two URDF links and its nominal parameters."""
    import numpy as np

    from . import urdf

    robot = urdf.load(args.urdf)
    chain = urdf.build_chain(robot, args.start, args.end, _parse_freeze(args.freeze), name="chain")
    print(f"{robot.name}: {args.start} -> {args.end}, {chain.n_joints} joints, {chain.n_params} parameters")
    for i, name in enumerate(chain.joint_names):
        print(f"  joint {i + 1:2d} {name:24s} screw {np.array2string(chain.screws[i] + 0.0, precision=3)}")
    for b, xi in chain.unpack(chain.nominal).items():
        print(f"  block {b:28s} xi = {np.array2string(xi, precision=5, suppress_small=True)}")
    T = chain.fk(np.zeros(chain.n_joints))
    print(f"  g(0) translation [m]: {np.array2string(T[:3, 3], precision=5)}")
    return 0


def cmd_simulate(args) -> int:
    """Simulate a walk of the actual robot and write its logs in poecal's input formats."""
    from dataclasses import replace

    from . import data, pairs
    from . import simulate as sim_mod

    robot = sim_mod.Robot.load(sim_mod.RobotSpec.from_dir(args.robot))
    gait = sim_mod.Gait(pattern=args.pattern, duration_s=args.duration, radius_m=args.radius,
                        step_length_m=args.step_length, step_height_m=args.step_height, tilt_rad=args.tilt,
                        joint_rate_hz=args.joint_rate, camera_rate_hz=args.camera_rate)
    noise = sim_mod.Noise.preset(args.noise)
    noise = replace(noise, outlier_fraction=args.outliers, encoder_std_rad=args.encoder_noise,
                    encoder_resolution_rad=args.encoder_resolution, clock_offset_s=args.clock_offset)
    if args.actual == "table":
        actual = robot.actual_parameters()
    else:
        actual = sim_mod.random_actual(robot.model, args.seed)
    print(f"simulating {gait.pattern} walk, {gait.duration_s:g} s, noise {args.noise}, seed {args.seed} ...",
          file=sys.stderr)
    sim = sim_mod.simulate(robot, gait, noise, args.seed, actual)
    sim_mod.write(sim, args.out)
    wd = pairs.walking_pairs(data.read_joints(f"{args.out}/joints.csv", robot.joint_names),
                             data.read_poses(f"{args.out}/camera.tum"), robot.support.chains["left"],
                             robot.support.chains["right"], epsilon_m=args.epsilon, clock_offset_s=args.clock_offset)
    print(f"wrote {args.out}: {sim.joint_time_s.size} joint samples at {gait.joint_rate_hz:g} Hz, "
          f"{sim.camera_time_s.size} camera frames at {gait.camera_rate_hz:g} Hz")
    print(f"single-support pairs (eps = {args.epsilon} m): left {wd.summary['pairs']['left']}, "
          f"right {wd.summary['pairs']['right']}")
    print("joint range [rad]: " + ", ".join(f"{k} {v:.3f}" for k, v in sim.joint_ranges().items()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="poecal", description="Humanoid kinematic calibration from walking logs.")
    p.add_argument("--version", action="version", version=f"poecal {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("chain", help="show the local-POE chain between two links of a URDF")
    c.add_argument("--urdf", required=True)
    c.add_argument("--from", dest="start", required=True, help="start link (e.g. the sole)")
    c.add_argument("--to", dest="end", required=True, help="end link (e.g. the camera)")
    c.add_argument("--freeze", nargs="*", metavar="JOINT=VALUE", help="hold joints at a value")
    c.set_defaults(func=cmd_chain)

    d = sub.add_parser("demo", help="the paper's experiment end to end (simulate, calibrate, evaluate, report)")
    d.add_argument("--out", default="poecal-demo", help="result folder (default: ./poecal-demo)")
    d.add_argument("--duration", type=float, default=15.0, help="walk duration [s]")
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--solver", default="gn", choices=["gn", "lm", "ipopt"])
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser("report", help="(re)generate report.html and the PNG figures of a result folder")
    r.add_argument("dir")
    r.set_defaults(func=cmd_report)

    st = sub.add_parser("study", help="systematic studies: run a grid of seeded trials, summarize the results")
    st_sub = st.add_subparsers(dest="study_command", required=True)
    sr = st_sub.add_parser("run", help="run a study file's unfinished trials")
    sr.add_argument("study", help="study file (TOML), e.g. studies/noise.toml")
    sr.add_argument("--out", required=True, help="results folder (one Parquet file per trial)")
    sr.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1)), help="local processes")
    sr.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://HOST:8786")
    sr.add_argument("--quiet", action="store_true", help="no progress bar")
    sr.set_defaults(func=cmd_study_run)
    ss = st_sub.add_parser("summarize", help="grouped tables and plots of a results folder")
    ss.add_argument("dir")
    ss.add_argument("--no-plots", action="store_true")
    ss.set_defaults(func=cmd_study_summarize)

    g = sub.add_parser("codegen", help="generate C code of a calibration result (forward kinematics, residual)")
    g.add_argument("--result", required=True, help="folder written by poecal calibrate or poecal demo")
    g.add_argument("--out", required=True, help="folder for the C sources")
    g.add_argument("--prefix", default="poecal", help="prefix of the C symbols (sanitised)")
    g.set_defaults(func=cmd_codegen)

    k = sub.add_parser("calibrate", help="calibrate legs and camera mount from joint and camera logs")
    k.add_argument("--urdf", required=True)
    k.add_argument("--joints", required=True, help="joint log: CSV or Parquet, 'time' [s] + one column per joint")
    k.add_argument("--poses", required=True, help="camera poses: TUM, or CSV/Parquet with TUM columns")
    k.add_argument("--left-foot", required=True, help="left sole link")
    k.add_argument("--right-foot", required=True, help="right sole link")
    k.add_argument("--camera", required=True, help="camera link whose poses the odometry gives")
    k.add_argument("--pelvis", default=None, help="pelvis link for support detection (default: where the legs meet)")
    k.add_argument("--out", required=True)
    k.add_argument("--epsilon", type=float, default=0.05, help="support threshold, paper eq. 1 [m]")
    k.add_argument("--solver", default="gn", choices=["gn", "lm", "ipopt"])
    k.add_argument("--bounds", default=None, help="box around nominal, e.g. 10mm,20mrad (ipopt)")
    k.add_argument("--prior", default=None, help="Gaussian prior at nominal, e.g. 2mm,5mrad")
    k.add_argument("--loss", default="l2", choices=["l2", "huber", "cauchy"])
    k.add_argument("--pairs", default="consecutive", choices=["consecutive", "span", "anchored"],
                   help="consecutive frames, every pair within --max-span, or every frame of a phase against an "
                        "unknown sole pose per phase (anchored: exact for --odometry pose)")
    k.add_argument("--max-span", type=float, default=0.5, help="span pairs: longest baseline [s]")
    k.add_argument("--odometry", default="increment", choices=["increment", "pose"],
                   help="the odometry's error: per frame-to-frame increment (accumulates; span pairs weigh 1/k) "
                        "or per pose (keyframe/map-based)")
    k.add_argument("--clock-offset", default="0", help="camera clock lag behind the joint clock [s], or auto: "
                                                      "estimate it (within --clock-offset-search of 0)")
    k.add_argument("--clock-offset-search", type=float, default=0.2, help="auto clock offset: search range [s]")
    k.add_argument("--freeze", nargs="*", metavar="JOINT=VALUE", help="joints held at a value (torso, neck)")
    k.add_argument("--noise-std", default="0.2mm,0.1mrad",
                   help="odometry noise std per residual component, e.g. 0.2mm,0.1mrad")
    k.add_argument("--max-std", type=float, default=3.0,
                   help="identify a direction only if its std is at most this [mm-equivalent]")
    k.add_argument("--damping", default="identity", choices=["identity", "link_length"], help="paper eq. 28 D")
    k.add_argument("--interpolation", default="cubic", choices=["cubic", "kernel"])
    k.add_argument("--bandwidth", type=float, default=None, help="kernel smoothing bandwidth [s]")
    k.add_argument("--contacts", nargs=2, metavar=("LEFT", "RIGHT"), default=None,
                   help="joint-log columns with contact flags or forces; override eq. 1")
    k.add_argument("--contact-threshold", type=float, default=0.5)
    k.set_defaults(func=cmd_calibrate)

    s = sub.add_parser("simulate", help="simulate a walk and its joint and camera logs")
    s.add_argument("--robot", required=True, help="folder with robot.json (e.g. datasets/dyros_jet)")
    s.add_argument("--pattern", default="circle", choices=["circle", "straight", "turn"])
    s.add_argument("--duration", type=float, default=15.0, help="seconds")
    s.add_argument("--radius", type=float, default=1.0, help="circle radius [m]")
    s.add_argument("--step-length", type=float, default=0.12, help="footstep to footstep [m]")
    s.add_argument("--step-height", type=float, default=0.10, help="swing foot lift [m]")
    s.add_argument("--tilt", type=float, default=0.0, help="pelvis roll/pitch oscillation amplitude [rad]")
    s.add_argument("--joint-rate", type=float, default=200.0, help="Hz")
    s.add_argument("--camera-rate", type=float, default=30.0, help="Hz")
    s.add_argument("--noise", default="paper", choices=["none", "paper", "gaussian", "keyframe"])
    s.add_argument("--outliers", type=float, default=0.0, help="fraction of increments with a gross error")
    s.add_argument("--encoder-noise", type=float, default=0.0, help="encoder noise std [rad]")
    s.add_argument("--encoder-resolution", type=float, default=0.0, help="encoder quantisation step [rad]")
    s.add_argument("--clock-offset", type=float, default=0.0, help="camera clock lag [s]")
    s.add_argument("--actual", default="table", choices=["table", "random"],
                   help="actual model: the robot's actual_parameters table, or a seeded random perturbation")
    s.add_argument("--epsilon", type=float, default=0.05, help="support threshold for the printed pair count [m]")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_simulate)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except PoecalError as e:
        print(f"poecal: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("poecal: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
