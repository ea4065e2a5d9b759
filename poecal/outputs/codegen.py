"""Generated C for deployment: the calibrated forward kinematics, the per-pair residual with its Jacobian and the
anchored-frame residual (per-pose odometry) with its Jacobians; for a walking calibration also the on-board
monitor (``<prefix>_monitor_init/update/solve``: the streaming estimator of :mod:`poecal.estimation.streaming`
with fixed memory, no allocation).

CasADi's code generator writes the numerical kernels (``<prefix>_model.c/.h``); poecal adds a documented
header with plain C signatures (``<prefix>_robot.h``), their implementation, a Makefile and an example
program. The monitor is plain C written once (``monitor.c.in``, ``monitor.h.in`` next to this module) with the
calibration's constants and sizes filled in, and a replay program (``monitor_replay``). Nothing from the URDF
becomes a C identifier: function names come from the chain names (``left``, ``right``) and the sanitised
``prefix``; joint and parameter names appear only as escaped string literals.
"""

from __future__ import annotations

import keyword
import os
import re
import textwrap
from pathlib import Path

from dataclasses import dataclass
from typing import Mapping

import casadi as cs
import numpy as np

from .. import files
from ..errors import InputError
from ..estimation import residual, streaming
from ..estimation.identify import parameter_scale
from ..geometry.chain import Chain, Expansion, Model
from . import results

__all__ = ["C_KEYWORDS", "c_identifier", "c_string", "Deflection", "generate"]

C_KEYWORDS = {
    "auto", "break", "case", "char", "const", "continue", "default", "do", "double", "else", "enum", "extern",
    "float", "for", "goto", "if", "inline", "int", "long", "register", "restrict", "return", "short", "signed",
    "sizeof", "static", "struct", "switch", "typedef", "union", "unsigned", "void", "volatile", "while",
    "_Bool", "_Complex", "_Imaginary", "main", "casadi",
}


def c_identifier(name: str, fallback: str = "poecal") -> str:
    """A valid, lower-case C identifier from any text (letters, digits, single underscores, so that CasADi
    accepts ``<it>_fk_left``); C keywords and CasADi's own ``casadi`` prefix are qualified.

    >>> c_identifier('my robot"; system("x"); //')
    'my_robot_system_x'
    >>> c_identifier("2leg"), c_identifier("int"), c_identifier("casadi_x")
    ('c_2leg', 'poecal_int', 'poecal_casadi_x')
    """
    s = re.sub(r"[^0-9A-Za-z]+", "_", name).strip("_").lower()
    s = re.sub(r"_+", "_", s)[:48].rstrip("_")
    if not s:
        s = fallback
    if s[0].isdigit():
        s = "c_" + s
    if s in C_KEYWORDS or keyword.iskeyword(s) or s.startswith("casadi"):
        s = f"{fallback}_{s}"
    return s


def c_string(text: str) -> str:
    """A C string literal of any text: printable ASCII kept, everything else escaped (octal), so a hostile
    name cannot end the literal or inject code.

    >>> c_string('a"b\\\\c*/')
    '"a\\\\"b\\\\\\\\c*\\\\057"'
    """
    out = []
    for ch in text.encode("utf-8"):
        c = chr(ch)
        if c == '"' or c == "\\":
            out.append("\\" + c)
        elif c == "/" or c == "?" or not (32 <= ch < 127):  # '/' breaks '*/' in comments, '?' trigraphs
            out.append(f"\\{ch:03o}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def _fk_function(chain: Chain, name: str, expansion: Expansion) -> cs.Function:
    q = cs.SX.sym("q", len(expansion.inputs))
    T = chain.fk_sym(expansion.apply(q), cs.DM(chain.nominal))
    # vec of T^T is row-major T; densify: generated code writes only the nonzeros of a sparse output
    return cs.Function(name, [q], [cs.densify(cs.vec(T.T))], ["q"], ["T"])


def _residual_function(chain: Chain, name: str, expansion: Expansion) -> cs.Function:
    n, P = len(expansion.inputs), chain.n_params
    qa, qb, p = cs.SX.sym("q_a", n), cs.SX.sym("q_b", n), cs.SX.sym("p", P)
    dg_rm = cs.SX.sym("dg", 16)
    dg = cs.reshape(dg_rm, 4, 4).T  # row-major input
    r = residual.relative_residual(chain, expansion.apply(qa), expansion.apply(qb), dg, p)
    J = cs.jacobian(r, p)
    return cs.Function(name, [qa, qb, dg_rm, p], [cs.densify(r), cs.densify(cs.vec(J.T))],
                       ["q_a", "q_b", "dg", "p"], ["r", "J"])


def _anchored_function(chain: Chain, name: str, expansion: Expansion) -> cs.Function:
    n, P = len(expansion.inputs), chain.n_params
    q, p = cs.SX.sym("q", n), cs.SX.sym("p", P)
    T_rm, A_rm, d = cs.SX.sym("T", 16), cs.SX.sym("A", 16), cs.SX.sym("delta", 6)
    r_d = residual.anchored_residual(chain, expansion.apply(q), cs.reshape(T_rm, 4, 4).T, cs.reshape(A_rm, 4, 4).T, d, p)
    r, J_A, J = cs.substitute([r_d, cs.jacobian(r_d, d), cs.jacobian(r_d, p)], [d], [cs.SX.zeros(6)])
    return cs.Function(name, [q, T_rm, A_rm, p], [cs.densify(r), cs.densify(cs.vec(J_A.T)), cs.densify(cs.vec(J.T))],
                       ["q", "T", "A", "p"], ["r", "J_A", "J"])


@dataclass(frozen=True)
class Deflection:
    """Joint compliance for the generated FK: the link angle is ``q + factor[j] * tau[j]`` (rad, factor rad per
    N m), with ``torque`` saying which torque ``tau`` is (it goes into the header)."""

    factor: Mapping[str, float]
    torque: str


def _fk_deflected_function(chain: Chain, name: str, expansion: Expansion, factor: np.ndarray) -> cs.Function:
    q, tau = cs.SX.sym("q", len(expansion.inputs)), cs.SX.sym("tau", len(expansion.inputs))
    T = chain.fk_sym(expansion.apply(q + cs.DM(factor) * tau), cs.DM(chain.nominal))
    return cs.Function(name, [q, tau], [cs.densify(cs.vec(T.T))], ["q", "tau"], ["T"])


def generate(model: Model, out: str | os.PathLike, prefix: str = "poecal",
             monitor: streaming.Monitor | None = None, deflection: Deflection | None = None) -> list[Path]:
    """Write the C sources for ``model`` (its nominal = the calibrated parameters) into the folder ``out``,
    replaced as a whole (all-or-nothing, like a result folder); with ``monitor`` (of the same model) also the
    on-board monitor; with ``deflection`` (a calibration's joint compliances) also each chain's FK from joint
    values and torques, ``<prefix>_fk_<chain>_deflected``. A chain with mimic joints takes the values of the joints
    that lead them (the ``<CHAIN>_JOINT_NAMES``), as a log has them."""
    if monitor is not None and monitor.model.param_names != model.param_names:
        raise ValueError("the monitor's model is not the model generated")
    pre = c_identifier(prefix)
    funcs = []
    for cname, chain in model.chains.items():
        cid = c_identifier(cname)
        e = model.expansion(chain.joint_names)
        funcs.append(("fk", cid, e, _fk_function(chain, f"{pre}_fk_{cid}_kernel", e)))
        if deflection is not None:
            followers = sorted(j for j in deflection.factor if j in chain.joint_names and j not in e.inputs)
            if followers:
                raise InputError(f"joint {followers[0]!r} is a mimic joint with a compliance: the generated C takes "
                                 "the leaders' values and torques only; calibrate with its compliance off")
            factor = np.array([deflection.factor.get(j, 0.0) for j in e.inputs])
            funcs.append(("deflected", cid, (e, factor, deflection.torque),
                          _fk_deflected_function(chain, f"{pre}_fk_{cid}_deflected_kernel", e, factor)))
        funcs.append(("residual", cid, e, _residual_function(chain, f"{pre}_residual_{cid}_kernel", e)))
        funcs.append(("anchored", cid, e, _anchored_function(chain, f"{pre}_anchored_residual_{cid}_kernel", e)))
    model_c = f"{pre}_model.c"
    cg = cs.CodeGenerator(model_c, {"with_header": True, "casadi_real": "double", "casadi_int": "long long int"})
    for *_, f in funcs:
        cg.add(f)
    header, source = _wrapper(model, funcs, pre)
    texts = [(f"{pre}_robot.h", header), (f"{pre}_robot.c", source), ("example.c", _example(model, funcs, pre))]
    if monitor is not None:
        texts += list(_monitor_sources(monitor, funcs, pre).items())
    texts.append(("Makefile", _makefile(pre, monitor is not None)))
    names = [model_c, f"{pre}_model.h"] + [name for name, _ in texts]
    with results.writing(out, "c") as w:
        cg.generate(str(w.folder) + os.sep)
        for name, text in texts:
            files.write_text(w.folder / name, text)
        for name in names:
            w.path(name)
    return [Path(out) / n for n in names]


def _c_array(values, per_line: int = 6) -> str:
    vals = [repr(float(v)) for v in np.ravel(values)]
    return ",\n    ".join(", ".join(vals[i:i + per_line]) for i in range(0, len(vals), per_line))


def _monitor_sources(monitor: streaming.Monitor, funcs, pre: str) -> dict[str, str]:
    """``<pre>_monitor.h``, ``<pre>_monitor.c`` and ``monitor_replay.c`` for a :class:`streaming.Monitor`."""
    model = monitor.model
    P, up = model.n_params, pre.upper()
    blocks, block_of = streaming.joint_blocks(model.param_names)
    alpha = monitor.false_alarm / len(monitor.windows)
    thresholds = [streaming.chi2_threshold(d, alpha) for d in range(P + 1)]
    chains = [(cid, chain) for kind, cid, chain, _ in funcs if kind == "residual"]
    state_mb = 8 * (monitor.ring * (P * P + P) + len(monitor.windows) * (P * P + P) + 10 * P * P) / 1e6
    fill = {"@pre@": pre, "@PRE@": up, "@N_WINDOWS@": str(len(monitor.windows)), "@RING@": str(monitor.ring),
            "@N_BLOCKS@": str(len(blocks)), "@STATE_MB@": f"{state_mb:.0f}",
            "@WINDOWS_TEXT@": "/".join(str(n) for n in monitor.windows),
            "@CHAIN_DEFINES@": "\n".join(f"#define {up}_MONITOR_CHAIN_{cid.upper()} {i}"
                                         for i, (cid, _) in enumerate(chains))}
    dispatch = "\n".join(f"    case {i}: return {pre}_residual_{cid}(q_a, q_b, dg, p, r, J);"
                         for i, (cid, _) in enumerate(chains))
    constants = "\n".join([
        f"static const double pcm_p_ref[N] = {{\n    {_c_array(monitor.p_ref)}\n}};",
        f"static const double pcm_covariance[N * N] = {{\n    {_c_array(monitor.covariance)}\n}};",
        f"static const double pcm_prior_std[N] = {{\n    {_c_array(monitor.prior_std)}\n}};",
        f"static const double pcm_w[6] = {{{_c_array(monitor.w)}}};",
        f"static const double pcm_scale[N] = {{\n    {_c_array(parameter_scale(model.param_names))}\n}};",
        f"static const int pcm_block_of[N] = {{{', '.join(str(int(b)) for b in block_of)}}};",
        f"static const int pcm_windows[NW] = {{{', '.join(str(int(n)) for n in monitor.windows)}}};",
        f"const int {pre}_monitor_windows[NW] = {{{', '.join(str(int(n)) for n in monitor.windows)}}};",
        f"const double {pre}_monitor_false_alarm = {float(monitor.false_alarm)!r};",
        "/* the 1 - false_alarm / NW quantile of chi-square with 0..N degrees of freedom */",
        "static const double pcm_chi2_threshold[N + 1] = {\n    INFINITY, "
        + _c_array(thresholds[1:]) + "\n};",
        f"static const double pcm_min_information = {float(monitor.min_information)!r};",
        f"static const double pcm_forgetting = {float(monitor.forgetting)!r};",
        f"static const double pcm_name_sigma = {float(streaming.NAME_SIGMA)!r};",
        f"static const int pcm_min_phases_between_alarms = {int(monitor.min_phases_between_alarms)};",
        "/* the odometry's translations over the real ones (poecal calibrate --odometry-scale): divided out */",
        f"static const double pcm_odometry_scale = {float(monitor.odometry_scale)!r};",
        f"const char* const {pre}_monitor_block_names[NB] = {{\n    "
        + ",\n    ".join(c_string(b) for b in blocks) + "\n};",
        "",
        "static int pcm_chain_residual(int chain, const double* q_a, const double* q_b, const double dg[16],",
        "                              const double p[N], double r[6], double J[6 * N]) {",
        "    switch (chain) {", dispatch, "    default: return 2;", "    }", "}"])
    fill["@CONSTANTS@"] = constants
    fill["@MAX_JOINTS@"] = str(max(len(expansion.inputs) for _, expansion in chains))
    fill["@CHAINS_TEXT@"] = ", ".join(cid for cid, _ in chains)
    fill["@CHAIN_PARSE@"] = "\n".join(
        f'        if (strcmp(word, "{cid}") == 0) {{ chain = {i}; n = {up}_{cid.upper()}_N_JOINTS; }}'
        for i, (cid, _) in enumerate(chains))
    out = {}
    for name, template in ((f"{pre}_monitor.h", "monitor.h.in"), (f"{pre}_monitor.c", "monitor.c.in"),
                           ("monitor_replay.c", "monitor_replay.c.in")):
        text = (Path(__file__).with_name(template)).read_text()
        for key, value in fill.items():
            text = text.replace(key, value)
        out[name] = text
    return out


def _wrapper(model: Model, funcs, pre: str) -> tuple[str, str]:
    P = model.n_params
    up = pre.upper()
    names = ",\n    ".join(c_string(n) for n in model.param_names)
    values = ",\n    ".join(", ".join(repr(float(v)) for v in model.nominal[i:i + 6]) for i in range(0, P, 6))
    h = [f"/* {pre}_robot.h: calibrated kinematics generated by poecal. Do not edit; regenerate with",
         " *   poecal codegen --result RESULT_DIR --out OUT_DIR",
         " *",
         " * Conventions: metres and radians; 4x4 poses row-major (T[4*i + j] = row i, column j); twists and",
         " * residuals ordered (omega, v); joint values as in the URDF, in the order of <CHAIN>_JOINT_NAMES.",
         " * Build: make (or: cc -O2 -std=c99 -c " + f"{pre}_robot.c {pre}_model.c" + ").",
         " * All functions return 0 on success. They are reentrant (work arrays on the stack). */",
         f"#ifndef {up}_ROBOT_H", f"#define {up}_ROBOT_H", "", "#ifdef __cplusplus", 'extern "C" {', "#endif", "",
         f"#define {up}_N_PARAMS {P}", "",
         "/* Parameter names (URDF joint and component) and the calibrated values, in the vector order that the",
         " * residual functions take. */",
         f"extern const char* const {pre}_param_names[{up}_N_PARAMS];",
         f"extern const double {pre}_params_calibrated[{up}_N_PARAMS];", ""]
    c = [f'#include "{pre}_robot.h"', f'#include "{pre}_model.h"', "",
         f"const char* const {pre}_param_names[{up}_N_PARAMS] = {{\n    {names}\n}};", "",
         f"const double {pre}_params_calibrated[{up}_N_PARAMS] = {{\n    {values}\n}};", ""]
    for kind, cid, expansion, f in funcs:
        if kind == "deflected":
            expansion, factor, torque = expansion
            CID = cid.upper()
            text = (f"Joint compliance of the {cid} chain (rad per N m, in {pre}_{cid}_joint_names order): the link "
                    f"angle is q + {pre}_{cid}_compliance * tau, with tau {torque}.")
            lines = textwrap.wrap(text, 110)
            h += ["/* " + lines[0], *(" * " + ln for ln in lines[1:])]
            h[-1] += " */"
            h += [f"extern const double {pre}_{cid}_compliance[{up}_{CID}_N_JOINTS];",
                  "/* The pose of the chain's end with the joints deflected: T = g(q + compliance * tau). */",
                  f"int {pre}_fk_{cid}_deflected(const double q[{up}_{CID}_N_JOINTS], "
                  f"const double tau[{up}_{CID}_N_JOINTS], double T[16]);", ""]
            c += [f"const double {pre}_{cid}_compliance[{up}_{CID}_N_JOINTS] = {{{_c_array(factor)}}};", "",
                  f"int {pre}_fk_{cid}_deflected(const double q[{up}_{CID}_N_JOINTS], "
                  f"const double tau[{up}_{CID}_N_JOINTS], double T[16]) {{",
                  *_call(f, ["q", "tau"], ["T"]), "}", ""]
            continue
        n = len(expansion.inputs)
        CID = cid.upper()
        if kind == "fk":
            jn = ", ".join(c_string(j) for j in expansion.inputs)
            h += [f"#define {up}_{CID}_N_JOINTS {n}",
                  f"extern const char* const {pre}_{cid}_joint_names[{up}_{CID}_N_JOINTS];",
                  f"/* Pose of the camera link in the {cid} sole frame: T = g(q), 16 values row-major. */",
                  f"int {pre}_fk_{cid}(const double q[{up}_{CID}_N_JOINTS], double T[16]);", ""]
            c += [f"const char* const {pre}_{cid}_joint_names[{up}_{CID}_N_JOINTS] = {{{jn}}};", "",
                  f"int {pre}_fk_{cid}(const double q[{up}_{CID}_N_JOINTS], double T[16]) {{",
                  *_call(f, ["q"], ["T"]), "}", ""]
        elif kind == "anchored":
            h += ["/* Anchored-frame residual r = log((A g(q))^-1 T) of one frame, for per-pose odometry (keyframe,",
                  " * map-based) or a tracker: T the measured camera pose in the frame of its support phase (or",
                  " * tracker), A that frame's pose in the sole frame (unknown: estimated along with p), both",
                  " * row-major. J_A = dr/d delta for A -> A e^[delta], 6 x 6 row-major; J = dr/dp, 6 x N_PARAMS",
                  " * row-major. Pose noise T e^[e] gives r = e. */",
                  f"int {pre}_anchored_residual_{cid}(const double q[{up}_{CID}_N_JOINTS], const double T[16],",
                  f"    const double A[16], const double p[{up}_N_PARAMS], double r[6], double J_A[36],",
                  f"    double J[6 * {up}_N_PARAMS]);", ""]
            c += [f"int {pre}_anchored_residual_{cid}(const double q[{up}_{CID}_N_JOINTS], const double T[16],",
                  f"    const double A[16], const double p[{up}_N_PARAMS], double r[6], double J_A[36],",
                  f"    double J[6 * {up}_N_PARAMS]) {{",
                  *_call(f, ["q", "T", "A", "p"], ["r", "J_A", "J"]), "}", ""]
        else:
            h += ["/* Relative-pose residual r = log(dg dg_n^-1) of one pair (paper eq. 23) with dg_n = g(q_a)^-1",
                  " * g(q_b) predicted by parameters p, and its Jacobian J = dr/dp, 6 x N_PARAMS row-major",
                  " * (J[N_PARAMS*i + k]). dg: the measured camera increment T_a^-1 T_b, row-major. */",
                  f"int {pre}_residual_{cid}(const double q_a[{up}_{CID}_N_JOINTS], const double q_b[{up}_{CID}_N_JOINTS],",
                  f"    const double dg[16], const double p[{up}_N_PARAMS], double r[6], double J[6 * {up}_N_PARAMS]);",
                  ""]
            c += [f"int {pre}_residual_{cid}(const double q_a[{up}_{CID}_N_JOINTS], const double q_b[{up}_{CID}_N_JOINTS],",
                  f"    const double dg[16], const double p[{up}_N_PARAMS], double r[6], double J[6 * {up}_N_PARAMS]) {{",
                  *_call(f, ["q_a", "q_b", "dg", "p"], ["r", "J"]), "}", ""]
    h += ["#ifdef __cplusplus", "}", "#endif", f"#endif /* {up}_ROBOT_H */", ""]
    return "\n".join(h), "\n".join(c)


def _call(f: cs.Function, ins: list[str], outs: list[str]) -> list[str]:
    name = f.name()
    sz_iw, sz_w = max(int(f.sz_iw()), 1), max(int(f.sz_w()), 1)
    return [f"    const double* arg[{max(f.sz_arg(), 1)}] = {{{', '.join(ins)}}};",
            f"    double* res[{max(f.sz_res(), 1)}] = {{{', '.join(outs)}}};",
            f"    long long int iw[{sz_iw}];",
            f"    double w[{sz_w}];",
            f"    return {name}(arg, res, iw, w, 0);"]


def _example(model: Model, funcs, pre: str) -> str:
    up = pre.upper()
    chains = [(cid, chain) for kind, cid, chain, _ in funcs if kind == "fk"]
    lines = ["/* Minimal use of the generated kinematics. Usage:",
             " *   ./example                 poses of the camera at all-zero joints, and a zero residual",
             " *   ./example - < configs.txt one line per configuration, CHAIN q1 ... qn; prints CHAIN and T (16 values) */",
             "#include <stdio.h>", "#include <string.h>", f'#include "{pre}_robot.h"', "",
             "static void print_pose(const char* chain, const double T[16]) {",
             '    printf("%s", chain);',
             '    for (int i = 0; i < 16; ++i) printf(" %.17g", T[i]);',
             '    printf("\\n");', "}", "",
             "int main(int argc, char** argv) {",
             "    double T[16];",
             "    if (argc > 1 && strcmp(argv[1], \"-\") != 0) { fprintf(stderr, \"usage: example [- < configs.txt]\\n\"); return 2; }"]
    lines += ["    char chain[32];", "    if (argc > 1) {"]
    lines += ['        while (scanf("%31s", chain) == 1) {']
    for cid, chain in chains:
        CID = cid.upper()
        lines += [f'            if (strcmp(chain, "{cid}") == 0) {{',
                  f"                double q[{up}_{CID}_N_JOINTS];",
                  f"                for (int i = 0; i < {up}_{CID}_N_JOINTS; ++i) if (scanf(\"%lf\", &q[i]) != 1) return 1;",
                  f"                if ({pre}_fk_{cid}(q, T)) return 1;",
                  f'                print_pose("{cid}", T);',
                  "                continue;", "            }"]
    lines += ['            fprintf(stderr, "unknown chain %s\\n", chain);', "            return 1;", "        }",
              "        return 0;", "    }"]
    for cid, chain in chains:
        CID = cid.upper()
        lines += ["    {",
                  f"        double q[{up}_{CID}_N_JOINTS] = {{0}};",
                  f"        double r[6], J[6 * {up}_N_PARAMS];",
                  "        double I[16] = {1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1};",
                  f"        if ({pre}_fk_{cid}(q, T)) return 1;",
                  f'        print_pose("{cid}", T);',
                  f"        if ({pre}_residual_{cid}(q, q, I, {pre}_params_calibrated, r, J)) return 1;",
                  f'        printf("{cid} residual of a still pair: %g %g %g %g %g %g\\n", r[0], r[1], r[2], r[3], r[4], r[5]);',
                  "    }"]
    lines += ["    return 0;", "}", ""]
    return "\n".join(lines)


def _makefile(pre: str, with_monitor: bool = False) -> str:
    objs = f"{pre}_robot.o {pre}_model.o" + (f" {pre}_monitor.o" if with_monitor else "")
    programs = "example" + (" monitor_replay" if with_monitor else "")
    text = (f"# Build the generated kinematics: make; run: ./example\n"
            f"CC ?= cc\nCFLAGS ?= -O2 -std=c99\n\n"
            f"all: lib{pre}_robot.a {programs}\n\n"
            f"lib{pre}_robot.a: {objs}\n\tar rcs $@ $^\n\n"
            f"%.o: %.c\n\t$(CC) $(CFLAGS) -c $< -o $@\n\n"
            f"example: example.c lib{pre}_robot.a\n\t$(CC) $(CFLAGS) -o $@ example.c lib{pre}_robot.a -lm\n\n")
    if with_monitor:
        text += (f"monitor_replay: monitor_replay.c lib{pre}_robot.a\n"
                 f"\t$(CC) $(CFLAGS) -o $@ monitor_replay.c lib{pre}_robot.a -lm\n\n")
    return text + f"clean:\n\trm -f *.o lib{pre}_robot.a {programs}\n\n.PHONY: all clean\n"
