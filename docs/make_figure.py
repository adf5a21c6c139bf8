"""Draw docs/friction-vs-height.svg: the twin, the truth and the EKF estimate on a faulty rail.

Run: .venv/bin/python docs/make_figure.py   (seeded; regenerates the same figure)
"""

from pathlib import Path

import numpy as np

from liftcore.estimation import ekf as estimation
from liftcore.files import atomic_write_text
from liftcore.physics import sensors, twin
from liftcore.physics.params import preset
from liftcore.physics.rails import JointMisalignment


def polyline(h, f, x0, y0, w, hgt, hr, fr, color, dash=""):
    xs = x0 + (h - hr[0]) / (hr[1] - hr[0]) * w
    ys = y0 + hgt - (f - fr[0]) / (fr[1] - fr[0]) * hgt
    pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in zip(xs[::10], ys[::10]))
    return f'<polyline fill="none" stroke="{color}" stroke-width="2" {dash} points="{pts}"/>'


def main() -> None:
    params = preset("test-bench")
    fault = JointMisalignment(1.25, 1.0)
    truth = twin.simulate_trip(params, 0.35, 2.15, load_kg=10.0, faults=[fault])
    healthy = twin.simulate_trip(params, 0.35, 2.15, load_kg=10.0)
    log = sensors.trip_log(truth, trip_id="readme", mode="service", seed=1)
    res = estimation.run_ekf("x5np", "y6", log, params, twin_result=healthy)
    moving = np.abs(truth.outputs["v_cabin"]) > 0.45
    h = truth.height[moving]
    curves = [(-healthy.outputs["f_fric_cabin"][moving], "#888888", 'stroke-dasharray="6,4"', "twin (healthy rails)"),
              (-truth.outputs["f_fric_cabin"][moving], "#1f77b4", "", "true friction (joint 1 mm out at 1.25 m)"),
              (-res.estimate("f_fric_c")[moving], "#d62728", "", "EKF estimate (encoder + drive only)")]
    W, H, x0, y0, w, hg = 720, 380, 70, 20, 600, 300
    hr, fr = (0.6, 1.9), (15, 60)
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">',
             f'<rect x="{x0}" y="{y0}" width="{w}" height="{hg}" fill="white" stroke="#444"/>']
    for v in np.arange(0.6, 1.91, 0.2):
        x = x0 + (v - hr[0]) / (hr[1] - hr[0]) * w
        parts.append(f'<text x="{x:.0f}" y="{y0 + hg + 16}" text-anchor="middle">{v:.1f}</text>')
    for v in range(15, 61, 15):
        y = y0 + hg - (v - fr[0]) / (fr[1] - fr[0]) * hg
        parts.append(f'<text x="{x0 - 8}" y="{y + 4:.0f}" text-anchor="end">{v}</text>')
    parts.append(f'<text x="{x0 + w / 2}" y="{H - 8}" text-anchor="middle">cabin height (m), up trip at 0.5 m/s</text>')
    parts.append(f'<text x="14" y="{y0 + hg / 2}" transform="rotate(-90 14 {y0 + hg / 2})" text-anchor="middle">cabin guide friction (N)</text>')
    for k, (f, color, dash, label) in enumerate(curves):
        parts.append(polyline(h, f, x0, y0, w, hg, hr, fr, color, dash))
        parts.append(f'<line x1="{x0 + 12}" x2="{x0 + 40}" y1="{y0 + 18 + 18 * k}" y2="{y0 + 18 + 18 * k}" stroke="{color}" stroke-width="2" {dash}/>')
        parts.append(f'<text x="{x0 + 46}" y="{y0 + 22 + 18 * k}">{label}</text>')
    parts.append("</svg>")
    atomic_write_text(Path(__file__).with_name("friction-vs-height.svg"), "\n".join(parts) + "\n")


if __name__ == "__main__":
    main()
