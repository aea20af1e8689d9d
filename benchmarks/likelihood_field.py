"""Likelihood-field evaluation with gradient: points/s on one core, ours vs peers, one run.

    .venv/bin/python benchmarks/likelihood_field.py [--points 1000000] [--write]

Rows:
- interpolate (value + analytic gradient of the bilinear patch), factors.fields.DistanceField;
- peer: scipy.ndimage.map_coordinates(order=1), value only (same bilinear values);
- peer: map_coordinates on the value and on np.gradient grids (3 calls; a different,
  central-difference gradient);
- peer: a straightforward per-point Python loop (value + gradient), on a subset;
- the end-point model scan log-likelihood with its pose gradient (Thrun et al. table 6.3):
  prepared 1081-beam scans evaluated at many poses, one 1 M-beam batch, and the textbook
  per-beam loop on a subset.
Times are CPU-time (time.process_time, one thread) minima over repeats: the machine is
shared, and CPU time of this process is what "on one core" means. ``--write`` replaces the ``## Likelihood field`` section of BENCHMARKS.md.
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core

import argparse  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy import ndimage  # noqa: E402

from factors.fields import EndPointModel, LikelihoodFieldModel  # noqa: E402
from slam.datasets.simulated import room_world  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Likelihood field"


def best(fn, repeats: int) -> float:
    t = math.inf
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        t = min(t, time.process_time() - t0)
    return t


def naive_interpolate(field, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-point loop: the bilinear value and gradient, written out plainly."""
    D = field.distance
    h, w = D.shape
    res = field.resolution
    ox, oy = field.origin
    d = np.empty(len(pts))
    g = np.empty((len(pts), 2))
    for k, (x, y) in enumerate(pts):
        if not (ox <= x < ox + w * res and oy <= y < oy + h * res):
            d[k] = field.max_dist
            g[k] = 0.0
            continue
        u = (x - ox) / res - 0.5
        v = (y - oy) / res - 0.5
        j0, i0 = math.floor(u), math.floor(v)
        fu, fv = u - j0, v - i0
        j0c, j1c = min(max(j0, 0), w - 1), min(max(j0 + 1, 0), w - 1)
        i0c, i1c = min(max(i0, 0), h - 1), min(max(i0 + 1, 0), h - 1)
        a, b, c, e = D[i0c, j0c], D[i0c, j1c], D[i1c, j0c], D[i1c, j1c]
        d[k] = a * (1 - fu) * (1 - fv) + b * fu * (1 - fv) + c * (1 - fu) * fv + e * fu * fv
        g[k, 0] = ((b - a) * (1 - fv) + (e - c) * fv) / res
        g[k, 1] = ((c - a) * (1 - fu) + (e - b) * fu) / res
    return d, g


def naive_scan_loglik(field, model: EndPointModel, pose, ranges, angles) -> float:
    """Thrun et al. table 6.3 as a per-beam loop (value only), normalised end-point density."""
    x, y, th = pose
    s = model.sigma_hit
    z = 2 * (0.5 * (1 + math.erf(model.max_dist / (s * math.sqrt(2))))) - 1
    q = 0.0
    for r, a in zip(ranges, angles):
        if r >= model.range_max:
            continue
        px = x + r * math.cos(th + a)
        py = y + r * math.sin(th + a)
        dist = naive_interpolate(field, np.array([[px, py]]))[0][0]
        p = (model.z_hit * 2 * math.exp(-0.5 * (dist / s) ** 2) / (math.sqrt(2 * math.pi) * s * z)
             + model.z_rand / model.max_dist)
        q += math.log(p)
    return q


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--naive", type=int, default=20_000, help="points for the per-point loop")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--write", action="store_true", help="update BENCHMARKS.md")
    args = ap.parse_args(argv)

    world = room_world(0)                                 # 20 m x 14 m at 0.05 m: 280 x 400 cells
    field = world.distance_field(max_dist=1.0)
    rng = np.random.default_rng(0)
    x0, x1, y0, y1 = field.extent
    N = args.points
    pts = np.c_[rng.uniform(x0, x1, N), rng.uniform(y0, y1, N)]
    rows: list[tuple[str, int, float, str]] = []         # (what, n, seconds, unit)

    t = best(lambda: field.interpolate(pts), args.repeats)
    rows.append(("ours: DistanceField.interpolate, value + gradient", N, t, "points"))
    t = best(lambda: field.interpolate(pts, check=False), args.repeats)
    rows.append(("ours: interpolate(check=False), value + gradient", N, t, "points"))
    px, py = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
    t = best(lambda: field.interpolate_xy(px, py), args.repeats)
    rows.append(("ours: interpolate_xy (separate x, y arrays)", N, t, "points"))

    def mapc():
        u = (pts[:, 0] - field.origin[0]) / field.resolution - 0.5
        v = (pts[:, 1] - field.origin[1]) / field.resolution - 0.5
        return ndimage.map_coordinates(field.distance, [v, u], order=1, mode="nearest")
    t_mc = best(mapc, args.repeats)
    rows.append(("peer: ndimage.map_coordinates(order=1), value only", N, t_mc, "points"))
    gy_grid, gx_grid = np.gradient(field.distance, field.resolution)

    def mapc3():
        u = (pts[:, 0] - field.origin[0]) / field.resolution - 0.5
        v = (pts[:, 1] - field.origin[1]) / field.resolution - 0.5
        return [ndimage.map_coordinates(G, [v, u], order=1, mode="nearest")
                for G in (field.distance, gx_grid, gy_grid)]
    rows.append(("peer: map_coordinates x3 (value, np.gradient grids)", N,
                 best(mapc3, max(args.repeats // 2, 1)), "points"))
    M = min(args.naive, N)
    t_naive = best(lambda: naive_interpolate(field, pts[:M]), 1)
    rows.append(("peer: per-point Python loop, value + gradient", M, t_naive, "points"))
    # agreement of ours with both peers
    d_ours, g_ours = field.interpolate(pts[:M])
    d_nv, g_nv = naive_interpolate(field, pts[:M])
    err_val = float(max(np.abs(d_ours - mapc()[:M]).max(), np.abs(d_ours - d_nv).max()))
    err_grad = float(np.abs(g_ours - g_nv).max())

    # ---- end-point model: scan log-likelihood + pose gradient
    model = EndPointModel(sigma_hit=0.1, z_hit=0.9, z_rand=0.1, max_dist=1.0, range_max=30.0)
    lf = LikelihoodFieldModel(field, model)
    B = 1081
    angles = np.linspace(-3 * np.pi / 4, 3 * np.pi / 4, B)
    ranges = rng.uniform(0.5, 10.0, B)
    pose = np.array([10.0, 7.0, 0.3])
    scan = lf.prepare(ranges, angles)
    n_eval = 2000
    poses = pose + rng.normal(0, 0.05, (n_eval, 3))
    t = best(lambda: [lf.loglik_and_grad(p, scan) for p in poses], max(args.repeats // 3, 1))
    rows.append((f"ours: loglik_and_grad, prepared {B}-beam scan x {n_eval} poses", B * n_eval, t,
                 "beams"))
    t = best(lambda: [lf.scan_loglik_and_grad(p, ranges, angles) for p in poses[:500]],
             max(args.repeats // 3, 1))
    rows.append((f"ours: scan_loglik_and_grad (validates each call), {B} beams x 500", B * 500, t,
                 "beams"))
    big_a = rng.uniform(-np.pi, np.pi, N)
    big_r = rng.uniform(0.5, 10.0, N)
    big = lf.prepare(big_r, big_a)
    t = best(lambda: lf.loglik_and_grad(pose, big), args.repeats)
    rows.append((f"ours: loglik_and_grad, one {N // 1000}k-beam batch", N, t, "beams"))
    n_nv = 10
    t_nv_scan = best(lambda: [naive_scan_loglik(field, model, p, ranges, angles)
                              for p in poses[:n_nv]], 1)
    rows.append((f"peer: table 6.3 per-beam Python loop, value only, {B} x {n_nv}", B * n_nv,
                 t_nv_scan, "beams"))
    ll_ref = naive_scan_loglik(field, model, pose, ranges, angles)
    ll_ours = lf.scan_loglik(pose, ranges, angles)
    err_ll = abs(ll_ref - ll_ours) / abs(ll_ref)

    # ---- table
    lines = [f"| what | n | time | rate (M/s) | ours / this |", "|---|---:|---:|---:|---:|"]
    interp_rate = N / rows[0][2]
    scan_rate = (B * n_eval) / rows[6][2]
    for what, n, t, unit in rows:
        rate = n / t
        base = interp_rate if unit == "points" else scan_rate
        ratio = f"{base / rate:.2f}x"
        lines.append(f"| {what} | {n:,} {unit} | {t * 1e3:.1f} ms | {rate / 1e6:.2f} | {ratio} |")
    target = 10e6
    summary = [
        f"Grid: room_world(0), {field.shape[0]} x {field.shape[1]} cells at {field.resolution} m, "
        f"max_dist {field.max_dist} m; points uniform over the grid.",
        f"Ratios: rate of the first `ours` row of each unit (interpolate; prepared scans) over "
        f"the row's rate.",
        f"Agreement on {M:,} points: value vs map_coordinates and loop {err_val:.1e} m; gradient "
        f"vs loop {err_grad:.1e}; scan log-likelihood vs loop rel. {err_ll:.1e}.",
        f"Target >= 10 M/s with gradient: interpolate {interp_rate / 1e6:.1f} M points/s "
        f"({'met' if interp_rate >= target else 'MISSED'}); end-point scan log-likelihood with "
        f"pose gradient {scan_rate / 1e6:.1f} M beams/s on {B}-beam scans "
        f"({'met' if scan_rate >= target else 'MISSED'}), "
        f"{N / rows[8][2] / 1e6:.1f} M beams/s on one large batch.",
        f"Machine: {platform.processor() or platform.machine()}, numpy {np.__version__}, "
        f"python {platform.python_version()}, 1 thread, load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (shared).",
    ]
    text = "\n".join(lines + [""] + summary)
    print(text)
    if args.write:
        cmd = "OMP_NUM_THREADS=1 .venv/bin/python benchmarks/likelihood_field.py --write"
        section = f"{SECTION}\n\n```\n{cmd}\n```\n\n{text}\n"
        path = ROOT / "BENCHMARKS.md"
        old = path.read_text() if path.exists() else "# Benchmarks\n"
        if SECTION in old:
            a = old.index(SECTION)
            b = old.find("\n## ", a + len(SECTION))
            new = old[:a] + section + (old[b + 1:] if b >= 0 else "")
        else:
            new = old.rstrip("\n") + "\n\n" + section
        path.write_text(new)
        print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
