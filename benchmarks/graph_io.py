"""factors.io.save_graph / load_graph vs gtsam's own serialize() / deserialize(), same graphs.

Three graphs, each with its Values (a chain of N Pose2 poses):
    gaussian   Prior + N-1 BetweenFactorPose2, Diagonal noise        (gtsam's archive works)
    mixture    the same with factors.noise.GaussianUniform noise     (gtsam's archive loads, but
                                                                      error() fails: callbacks)
    scan       mixture chain + one scan-to-scan factor per edge      (gtsam cannot serialize)
               (factors.scan, 181 beams of a simulated room)
For each: save / load seconds, file size, and whether the loaded graph gives the same error().
Best of ``--repeat`` runs; the machine load (os.getloadavg) is printed with the table.

    python benchmarks/graph_io.py [--poses 5000] [--scan-poses 300] [--repeat 3]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from factors import io as fio  # noqa: E402
from factors import noise  # noqa: E402
from factors.scan import scan_to_scan_factor  # noqa: E402

X = gtsam.symbol_shorthand.X


def _room_ranges(x: float, y: float, th: float, ang: np.ndarray, a: float = 6.0, b: float = 4.0) -> np.ndarray:
    """Ranges from (x, y, th) to the walls of the box [-a, a] x [-b, b]."""
    t = th + ang
    dx, dy = np.cos(t), np.sin(t)
    with np.errstate(divide="ignore"):
        tx = np.where(dx > 0, (a - x) / dx, (-a - x) / dx)
        ty = np.where(dy > 0, (b - y) / dy, (-b - y) / dy)
    return np.minimum(np.abs(tx), np.abs(ty))


def build(kind: str, n: int) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The benchmark graph ``kind`` over n poses (see the module docstring)."""
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    diag = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.02]))
    nm = diag if kind == "gaussian" else noise.GaussianUniform([0.05, 0.05, 0.02], 0.9, 0.01).model()
    g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), diag))
    ang = np.linspace(-np.pi / 2, np.pi / 2, 181)
    poses = [(0.5 * np.cos(0.01 * i), 0.5 * np.sin(0.01 * i), 0.01 * i) for i in range(n)]
    for i, p in enumerate(poses):
        v.insert(X(i), gtsam.Pose2(*p))
        if i:
            g.add(gtsam.BetweenFactorPose2(X(i - 1), X(i), gtsam.Pose2(*poses[i - 1]).between(gtsam.Pose2(*p)), nm))
            if kind == "scan":
                g.add(scan_to_scan_factor(X(i - 1), X(i), _room_ranges(*poses[i - 1], ang), ang,
                                          _room_ranges(*p, ang), ang, max_range=20.0, subsample=2,
                                          resolution=0.05))
    return g, v


def best(fun, repeat: int) -> tuple[float, object]:
    out, ts = None, []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fun()
        ts.append(time.perf_counter() - t)
    return min(ts), out


def ours(g, v, path: Path, repeat: int) -> dict:
    ts, p = best(lambda: fio.save_graph(path, g, v), repeat)
    tl, (g2, v2) = best(lambda: fio.load_graph(p), repeat)
    return {"save": ts, "load": tl, "mb": p.stat().st_size / 1e6, "same": g2.error(v2) == g.error(v)}


def gtsam_archive(g, v, repeat: int) -> dict:
    try:
        ts, (a, b) = best(lambda: (g.serialize(), v.serialize()), repeat)
    except Exception as e:  # noqa: BLE001  (report whatever gtsam raises)
        return {"error": f"serialize: {type(e).__name__}: {str(e)[:40]}"}

    def load():
        h, w = gtsam.NonlinearFactorGraph(), gtsam.Values()
        h.deserialize(a)
        w.deserialize(b)
        return h, w
    tl, (h, w) = best(load, repeat)
    try:
        same = h.error(w) == g.error(v)
    except Exception as e:  # noqa: BLE001
        same = f"error(): {type(e).__name__}: {str(e)[:30]}"
    return {"save": ts, "load": tl, "mb": (len(a) + len(b)) / 1e6, "same": same}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=5000, help="poses of the gaussian / mixture chains")
    ap.add_argument("--scan-poses", type=int, default=300, help="poses of the scan graph")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for kind, n in (("gaussian", a.poses), ("mixture", a.poses), ("scan", a.scan_poses)):
            g, v = build(kind, n)
            rows.append((kind, g.size(), ours(g, v, Path(d) / kind, a.repeat), gtsam_archive(g, v, a.repeat)))
    print(f"load average {os.getloadavg()[0]:.1f} (2 cores); best of {a.repeat}")
    print("| graph | factors | ours save s | ours load s | ours MB | same error | gtsam save s | gtsam load s "
          "| gtsam MB | gtsam same error | load ratio ours/gtsam |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for kind, nf, o, r in rows:
        if "error" in r:
            tail = f"| {r['error']} | | | | |"
        else:
            ratio = f"{o['load'] / r['load']:.1f}" if r["same"] is True else "(gtsam's copy is broken)"
            tail = f"| {r['save']:.3f} | {r['load']:.3f} | {r['mb']:.2f} | {r['same']} | {ratio} |"
        print(f"| {kind} | {nf} | {o['save']:.3f} | {o['load']:.3f} | {o['mb']:.2f} | {o['same']} {tail}")


if __name__ == "__main__":
    main()
