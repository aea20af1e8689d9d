"""Laser SLAM 2D benchmark: Kümmerle relations error on Intel and FR079, split into short
(< 30 s) and long (> 120 s) relations, for ours (defaults) and three peers run on the same input
in the same run: our front end alone (no loop closing), the previous front end alone (scan
matches only, no odometry factors) and the raw odometry; runs to the end with PNG maps on
MIT CSAIL, fr-clinic (ROBOTLASER1, 180/181 beams) and FR101; cost per pose-graph iteration at
four sizes; the scan factor's evaluation rate (error + Jacobian) vs a per-beam loop.
One set of defaults for every log (no per-log override).

    .venv/bin/python benchmarks/laser2d.py [--out out/bench_laser] [--figures benchmarks/figures]
        [--only intel,fr079,maps,graph,factor] [--max-scans N] [--no-peers]

Prints markdown tables (for BENCHMARKS.md, section "Laser SLAM 2D") and writes PNG maps.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from slam.datasets import dataset_path  # noqa: E402
from slam.datasets.carmen import Relations, laser_mount, read_carmen, read_relations  # noqa: E402
from slam.evaluate import relations_error  # noqa: E402
from slam.frontend2d import FrontEndConfig  # noqa: E402
from slam.laser2d import LaserConfig, build_map, odometry_at_scans, run_laser_slam  # noqa: E402

RUNS = {
    "intel": ("intel_lab/intel.clf.bz2", "intel_lab/intel.relations", "flaser"),
    "fr079": ("fr079/fr079.clf.bz2", "fr079/fr079.relations", "flaser"),
    "mit_csail": ("mit_csail/mit-csail.clf.bz2", None, "flaser"),
    "fr_clinic": ("fr_clinic/fr-clinic_robotlaser.clf.bz2", None, "flaser"),
    "fr101": ("fr101/freiburg-101-corrected.log.gz", None, "odom"),
}
PUBLISHED = {"intel": "graph mapping 0.031 ± 0.026, GMapping 0.070 ± 0.083, scan matching 0.220 ± 0.296",
             "fr079": "graph mapping 0.056 ± 0.042, GMapping 0.061 ± 0.044"}
METHODS = {  # name -> LaserConfig changes (the same for every log)
    "ours": {},
    "ours, front end only": {"loop_closing": False},
    "previous front end only (matches, no odometry)": {"loop_closing": False,
                                                       "front_end": FrontEndConfig(odometry_factors=False)},
}


def split_relations(rel: Relations) -> dict[str, Relations]:
    """all / short (< 30 s between the two scans) / long (> 120 s), as in issue 9."""
    dt = np.abs(np.array([float(t) for t in rel.t2]) - np.array([float(t) for t in rel.t1]))
    out = {"all": rel}
    for name, sel in (("short", dt < 30.0), ("long", dt > 120.0)):
        idx = np.flatnonzero(sel)
        out[name] = Relations([rel.t1[i] for i in idx], [rel.t2[i] for i in idx], rel.rel[idx].reshape(-1, 3))
    return out


def load(name: str, max_scans: int | None):
    log_file, rel_file, odo_mode = RUNS[name]
    log = read_carmen(dataset_path(*log_file.split("/")), max_scans=max_scans)
    odo = None
    if odo_mode == "odom":
        odo = odometry_at_scans(log.scans, np.array([o.time for o in log.odometry]),
                                np.array([o.pose for o in log.odometry]), "odom", laser_mount(log.scans, log.params),
                                stalls=LaserConfig().retime_stalls)   # as the CLI
    rel = None
    if rel_file:
        rel = read_relations(dataset_path(*rel_file.split("/")))
        if max_scans is not None:
            rel = rel.within(log.stamps())
    return log, odo, odo_mode, rel


def run_dataset(name: str, out: Path, figures: Path | None, max_scans: int | None, progress: bool,
                methods=("ours",)) -> dict:
    log, odo, odo_mode, rel = load(name, max_scans)
    row = {"name": name, "scans": len(log.scans), "methods": {}}
    for m in methods:
        cfg = LaserConfig(progress=progress, odometry=odo_mode, **METHODS[m])
        load0 = os.getloadavg()[0]
        res = run_laser_slam(log.scans, cfg, odometry=odo, mount=laser_mount(log.scans, log.params))
        r = {"keyframes": len(res.keyframes), "loop_closures": res.accepted_closures,
             "candidates": len(res.loop_closures), "seconds": res.seconds, "load": load0,
             "stats": res.stats}
        if rel is not None:
            r["errors"] = {k: relations_error((res.stamps, res.robot_poses), v) for k, v in split_relations(rel).items()
                           if len(v)}
        if m == "ours":
            row["result"] = res
            if rel is not None:
                row["odometry"] = {k: relations_error((res.stamps, res.robot_odometry), v)
                                   for k, v in split_relations(rel).items() if len(v)}
            t0 = time.perf_counter()
            grid = build_map(res, log.scans, 0.05, progress=False)
            files = grid.save(out / f"{name}_map")
            row["map"] = str(files["png"])
            if figures is not None:
                figures.mkdir(parents=True, exist_ok=True)
                row["figure"] = str(save_figure(files["png"], figures / f"laser2d_{name}.png"))
            row["map_seconds"] = time.perf_counter() - t0
        row["methods"][m] = r
    return row


def save_figure(png: Path, path: Path, max_side: int = 2000) -> Path:
    """The map's own PNG (one pixel per 5 cm cell, map_server grey levels) for BENCHMARKS.md,
    shrunk (area average) to at most ``max_side`` pixels so that the file stays small."""
    from PIL import Image
    Image.MAX_IMAGE_PIXELS = None
    im = Image.open(png)
    if max(im.size) > max_side:
        im.thumbnail((max_side, max_side), Image.Resampling.BOX)
    im.save(path, optimize=True)
    return path


def graph_cost(res, sizes_frac=(0.25, 0.5, 0.75, 1.0), repeats: int = 7) -> list[dict]:
    """Cost of one optimisation iteration (linearize + sparse solve + retract: the work of one
    Gauss-Newton step, one LM trial) on the first K keyframes of the final pose graph (all factors
    whose keys are < K, loop closures with their mixture noise included), best of ``repeats``."""
    import gtsam

    from slam.laser2d import X
    g, v = res.graph, res.values
    K = len(res.keyframes)
    rows = []
    for f in sizes_frac:
        k = int(round(f * K))
        sub = gtsam.NonlinearFactorGraph()
        for i in range(g.size()):
            fac = g.at(i)
            if all(gtsam.Symbol(key).index() < k for key in fac.keys()):
                sub.add(fac)
        vals = gtsam.Values()
        for j in range(k):
            vals.insert(X(j), v.atPose2(X(j)))
        ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(sub)   # once per optimisation, as in LM
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            lin = sub.linearize(vals)
            delta = lin.optimize(ordering)
            vals.retract(delta)
            best = min(best, time.perf_counter() - t0)
        rows.append({"keyframes": k, "factors": sub.size(), "s_per_iter": best})
    return rows


def factor_rate(seconds: float = 2.0) -> list[dict]:
    """Beams per second of the scan-to-map error + Jacobian (factors.scan.ScanToMap) on Intel-like
    scans, batched (one call of 100k beams) and per scan (180 beams), vs a per-beam Python loop
    doing the same maths (the straightforward implementation), and gtsam's CustomFactor.linearize."""
    import gtsam

    from factors.fields import DistanceField
    from factors.scan import EndPointResidual, ScanToMap
    rng = np.random.default_rng(0)
    t = np.linspace(0, 2 * np.pi, 4000)
    walls = np.c_[8 * np.cos(t), 5 * np.sin(t)]
    field = DistanceField.from_points(walls, 0.025, max_dist=0.5)
    res = EndPointResidual.make(0.05, 0.9, 0.5, 80.0, 0.1)
    rows = []
    pose = gtsam.Pose2(0.1, -0.2, 0.05)

    def rate(fun, beams):
        """Best of repeated timings (timeit's rule: the minimum is the least disturbed by the other
        processes sharing the 2 cores); each timing is >= 20 ms of calls."""
        reps = 1
        t0 = time.perf_counter()
        fun()
        one = time.perf_counter() - t0
        reps = max(1, int(0.02 / max(one, 1e-7)))
        best, t_end = np.inf, time.perf_counter() + seconds
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            for _ in range(reps):
                fun()
            best = min(best, (time.perf_counter() - t0) / reps)
        return beams / best

    pts_big = walls[rng.integers(0, len(walls), 100_000)] + rng.normal(0, 0.03, (100_000, 2))
    big = ScanToMap(field, pts_big, res)
    rows.append({"what": "ScanToMap.error_vector, 100k beams per call", "beams_per_s": rate(lambda: big.error_vector(pose), 100_000)})
    small = ScanToMap(field, pts_big[:180], res)
    rows.append({"what": "ScanToMap.error_vector, one 180-beam scan per call", "beams_per_s": rate(lambda: small.error_vector(pose), 180)})
    f = small.factor(0)
    vals = gtsam.Values()
    vals.insert(0, pose)
    rows.append({"what": "gtsam CustomFactor.linearize, 180-beam scan", "beams_per_s": rate(lambda: f.linearize(vals), 180)})

    m = res.model
    lp0 = res.log_p0

    def loop():  # per-beam loop: same maths, no vectorisation
        x, y, th = pose.x(), pose.y(), pose.theta()
        c, s = np.cos(th), np.sin(th)
        out = []
        for px, py in pts_big[:180]:
            wx, wy = c * px - s * py + x, s * px + c * py + y
            d, g = field.interpolate(np.array([[wx, wy]]), check=False)
            lp, dlp, _ = m.logpdf_and_grad(d)
            e = np.sqrt(max(2 * res.alpha * (lp0 - lp[0]), 0.0))
            de = -res.alpha * dlp[0] / e if e > 1e-9 else 0.0
            gx, gy = c * g[0, 0] + s * g[0, 1], -s * g[0, 0] + c * g[0, 1]
            out.append((e, de * gx, de * gy, de * (gy * px - gx * py)))
        return out
    rows.append({"what": "per-beam Python loop (peer), 180-beam scan", "beams_per_s": rate(loop, 180)})
    return rows


def fmt_err(e: dict) -> str:
    return f"{e['trans_mean_m']:.4f} ± {e['trans_std_m']:.4f} | {e['rot_mean_deg']:.3f} ± {e['rot_std_deg']:.3f}"


def fmt_split(errs: dict) -> str:
    cells = []
    for k in ("all", "short", "long"):
        e = errs.get(k)
        cells.append(f"{e['trans_mean_m']:.4f} ± {e['trans_std_m']:.4f} ({e['n']})" if e else "-")
    return " | ".join(cells)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench_laser"))
    ap.add_argument("--figures", type=Path, default=None, help="also write small PNG maps here")
    ap.add_argument("--only", default="intel,fr079,maps,graph,factor")
    ap.add_argument("--max-scans", type=int, default=None)
    ap.add_argument("--no-peers", action="store_true", help="ours only (no front-end-only peers)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    only = set(a.only.split(","))
    methods = ("ours",) if a.no_peers else tuple(METHODS)
    results: dict = {}
    rows = []
    for name in ("intel", "fr079"):
        if name in only:
            rows.append(run_dataset(name, a.out, a.figures, a.max_scans, not a.no_progress, methods))
    if rows:
        print("\n| log | method | keyframes | closures (accepted/verified) | trans err m, all relations (n) "
              "| short < 30 s (n) | long > 120 s (n) | rot err deg, all | seconds (load) |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            for m, v in r["methods"].items():
                e = v["errors"]
                print(f"| {r['name']} | {m} | {v['keyframes']} | {v['loop_closures']}/{v['candidates']} | "
                      f"{fmt_split(e)} | {e['all']['rot_mean_deg']:.3f} ± {e['all']['rot_std_deg']:.3f} | "
                      f"{v['seconds']:.1f} ({v['load']:.1f}) |")
            o = r["odometry"]
            print(f"| {r['name']} | raw odometry | | | {fmt_split(o)} | {o['all']['rot_mean_deg']:.3f} ± "
                  f"{o['all']['rot_std_deg']:.3f} | |")
            ours = r["methods"]["ours"]["errors"]["all"]["trans_mean_m"]
            ratios = ", ".join(f"{m}: {v['errors']['all']['trans_mean_m'] / ours:.2f}x" for m, v in r["methods"].items()
                               if m != "ours")
            print(f"| {r['name']} | ratio peer / ours (trans, all) | | | {ratios}; raw odometry: "
                  f"{o['all']['trans_mean_m'] / ours:.0f}x | | | | |")
        for r in rows:
            st = {k: (round(v, 1) if isinstance(v, float) else v) for k, v in r["methods"]["ours"]["stats"].items()}
            print(f"\n{r['name']}: published (Kümmerle et al. 2009, trans m): {PUBLISHED[r['name']]}; "
                  f"time split {st}; map {r['map']}")
        results["relations"] = [{k: v for k, v in r.items() if k != "result"} for r in rows]
    if "maps" in only:
        print("\n| log | settings | scans | keyframes | loop closures (accepted/verified) | seconds (load) | map |")
        print("|---|---|---|---|---|---|---|")
        for name in ("mit_csail", "fr_clinic", "fr101"):
            r = run_dataset(name, a.out, a.figures, a.max_scans, not a.no_progress)
            v = r["methods"]["ours"]
            print(f"| {name} | defaults | {r['scans']} | {v['keyframes']} | {v['loop_closures']}/{v['candidates']} | "
                  f"{v['seconds']:.1f} ({v['load']:.1f}) | {r.get('figure', r['map'])} |")
            results.setdefault("maps", []).append({k: v for k, v in r.items() if k != "result"})
    if "graph" in only:
        base = next((r["result"] for r in rows if r["name"] == "intel"), None)
        if base is None:
            base = run_dataset("intel", a.out, None, a.max_scans, not a.no_progress)["result"]
        g = graph_cost(base)
        print("\n| keyframes | factors | ms per iteration (linearize + solve + retract) | µs per keyframe |")
        print("|---|---|---|---|")
        for r in g:
            print(f"| {r['keyframes']} | {r['factors']} | {1e3 * r['s_per_iter']:.2f} | "
                  f"{1e6 * r['s_per_iter'] / r['keyframes']:.1f} |")
        results["graph"] = g
    if "factor" in only:
        fr = factor_rate()
        peer = fr[-1]["beams_per_s"]
        print("\n| scan factor evaluation (error + Jacobian) | M beams/s | ratio vs per-beam loop |")
        print("|---|---|---|")
        for r in fr:
            print(f"| {r['what']} | {r['beams_per_s'] / 1e6:.3f} | {r['beams_per_s'] / peer:.0f}x |")
        results["factor"] = fr
    if a.json:
        a.json.write_text(json.dumps(results, default=lambda o: float(o) if isinstance(o, np.floating) else str(o), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
