"""The report's SVG charts (poecal.outputs.charts): data land on the pixels a linear or log scale puts them at,
ticks are round and their labels exact and distinct, missing values break a line, and every label is escaped
text (the SVG is well-formed XML whose text is the label as given)."""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from poecal.outputs import charts

SVG = "{http://www.w3.org/2000/svg}"


def frame_of(svg: str) -> tuple[float, float, float, float]:
    """(left, top, right, bottom) of the first axes' frame."""
    m = re.search(r'<rect x="([\d.]+)" y="([\d.]+)" width="([\d.]+)" height="([\d.]+)" fill="none" stroke="#333"', svg)
    x, y, w, h = map(float, m.groups())
    return x, y, x + w, y + h


def marker_points(svg: str, color: str) -> np.ndarray:
    d = re.search(rf'<path d="([^"]+)" stroke="{color}" stroke-width="[\d.]+" stroke-linecap="round"/>', svg).group(1)
    return np.array([[float(a), float(b)] for a, b in re.findall(r"M(-?[\d.]+),(-?[\d.]+)h0", d)])


@pytest.mark.parametrize("log_x, log_y", [(False, False), (True, False), (False, True), (True, True)])
def test_points_land_where_the_scales_put_them(log_x, log_y):
    x = np.array([0.02, 0.5, 3.0, 40.0])
    y = np.array([1e-3, 0.2, 7.0, 11.0])
    fig = charts.Figure(600, 400)
    ax = fig.axes[0]
    ax.markers(x, y, color="#123456")
    ax.set(log_x=log_x, log_y=log_y, xlim=(0.01, 50.0), ylim=(5e-4, 20.0))
    svg = fig.to_svg()
    left, top, right, bottom = frame_of(svg)
    got = marker_points(svg, "#123456")

    def frac(v, lo, hi, log):
        return (math.log10(v) - math.log10(lo)) / (math.log10(hi) - math.log10(lo)) if log else (v - lo) / (hi - lo)

    want = np.array([[left + frac(a, 0.01, 50.0, log_x) * (right - left),
                      bottom - frac(b, 5e-4, 20.0, log_y) * (bottom - top)] for a, b in zip(x, y)])
    np.testing.assert_allclose(got, want, atol=0.051 + 0.051)  # both written to 0.1 px


def test_labels_are_escaped_text_and_the_svg_is_well_formed():
    nasty = 'L_<b>Hip</b> & "$\\alpha$"'
    fig = charts.Figure(500, 300, title=nasty)
    ax = fig.axes[0]
    ax.line([0, 1], [0, 1], color="#ff0000", label=nasty)
    ax.set(xlabel=nasty, ylabel=nasty, title=nasty, legend_loc="upper left",
           yticks=(np.array([0.0, 1.0]), [nasty, "plain"]))
    root = ET.fromstring(fig.to_svg())
    texts = [t.text for t in root.iter(f"{SVG}text")]
    assert texts.count(nasty) == 6  # figure title, axes title, x and y labels, a tick label, the legend entry
    assert not any(el.tag.endswith("b") for el in root.iter())  # the name's markup stayed text


def test_a_missing_value_breaks_the_line_and_a_log_axis_drops_what_it_cannot_show():
    fig = charts.Figure(500, 300)
    ax = fig.axes[0]
    ax.line([1, 2, 3, 4, 5], [1.0, 2.0, np.nan, 4.0, 5.0], color="#00ff00")
    ax.line([1, 2, 3], [0.0, 1.0, 10.0], color="#0000ff")
    ax.set(log_y=True)
    svg = fig.to_svg()
    green = re.search(r'<path d="([^"]+)" fill="none" stroke="#00ff00"', svg).group(1)
    blue = re.search(r'<path d="([^"]+)" fill="none" stroke="#0000ff"', svg).group(1)
    assert green.count("M") == 2 and green.count("L") == 2  # (1, 2) and (4, 5): two pieces
    assert blue.count("M") == 1 and blue.count("L") == 1  # 0 has no place on a log axis


@pytest.mark.parametrize("seed", range(40))
def test_ticks_are_round_cover_the_range_and_read_back_exactly(seed):
    rng = np.random.default_rng(seed)
    lo = rng.uniform(-1, 1) * 10.0 ** rng.integers(-4, 5)
    hi = lo + rng.uniform(0.05, 10) * 10.0 ** rng.integers(-3, 5)
    t = charts.nice_ticks(lo, hi)
    assert 3 <= t.size <= 11 and t[0] >= lo - 1e-9 * (hi - lo) and t[-1] <= hi + 1e-9 * (hi - lo)
    step = np.diff(t)
    np.testing.assert_allclose(step, step[0], rtol=1e-9)
    mantissa = step[0] / 10.0 ** math.floor(math.log10(step[0]))
    assert min(abs(mantissa - m) for m in (1, 2, 2.5, 5, 10)) < 1e-9
    labels = [charts.tick_label(v, t) for v in t]
    assert len(set(labels)) == len(labels)
    np.testing.assert_allclose([float(s) for s in labels], t, atol=1e-6 * step[0], rtol=2e-3)


def test_log_ticks_are_decades_and_their_halves_and_fifths_over_short_ranges():
    assert charts.log_ticks(0.03, 0.4).tolist() == [0.05, 0.1, 0.2]
    assert charts.log_ticks(1e-18, 1e3).tolist() == [10.0**e for e in range(-18, 4, 2)]
    assert charts.log_ticks(2.0, 900.0).tolist() == [2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0]
