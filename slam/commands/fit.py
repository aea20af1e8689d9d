"""``sensor-slam fit``: EM learning of the beam-model parameters (Thrun et al. table 6.2) from a
CSV of readings ``z`` and expected ranges ``z_exp`` (header row naming the columns)."""
from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np

from factors.beam import BeamFit, BeamMixture
from slam.plots import save_png


def register(sub) -> None:
    p = sub.add_parser("fit", help="fit the beam mixture (EM) to readings z / expected ranges z_exp from a CSV",
                       description=__doc__)
    p.add_argument("--csv", type=Path, required=True, help="CSV file; header names columns z and z_exp")
    p.add_argument("--z-max", type=float, required=True, help="sensor maximum range (m)")
    p.add_argument("--max-width", type=float, default=0.05,
                   help="width z_small of the narrow uniform p_max ending at z-max (default 0.05)")
    p.add_argument("--groups", default=None, metavar="COLUMN",
                   help="fit one parameter set per distinct value of this column")
    p.add_argument("--tol", type=float, default=1e-6, help="stop on mean log-likelihood change < tol")
    p.add_argument("--max-iter", type=int, default=200)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG",
                   help="write a histogram of the readings with the fitted density")
    p.set_defaults(func=run)


def read_csv(path: Path, z_max: float, group_column: str | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read columns z, z_exp (and the group column) from ``path``; every bad line raises
    ValueError naming ``path:line``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    z, c, g = [], [], []
    with open(path, newline="") as f:
        reader = csv.reader(f)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{path}:1: empty file (expected a header naming columns z and z_exp)") from None
        except csv.Error as e:
            raise ValueError(f"{path}:1: {e}") from None
        names = [h.strip() for h in header]
        need = ["z", "z_exp"] + ([group_column] if group_column else [])
        missing = [k for k in need if k not in names]
        if missing:
            raise ValueError(f"{path}:1: header {names} lacks column(s) {missing}")
        iz, ic = names.index("z"), names.index("z_exp")
        ig = names.index(group_column) if group_column else None
        width = len(names)
        lineno = 1
        try:
            for row in reader:
                lineno = reader.line_num
                if not row or all(not v.strip() for v in row):
                    continue
                if len(row) != width:
                    raise ValueError(f"{path}:{lineno}: expected {width} fields, got {len(row)}")
                try:
                    zi, ci = float(row[iz]), float(row[ic])
                except ValueError:
                    raise ValueError(f"{path}:{lineno}: not a number in z={row[iz]!r} / z_exp={row[ic]!r}") from None
                for name, v in (("z", zi), ("z_exp", ci)):
                    if not math.isfinite(v):
                        raise ValueError(f"{path}:{lineno}: {name} is not finite ({v})")
                    if v < 0:
                        raise ValueError(f"{path}:{lineno}: {name} is negative ({v})")
                if zi > z_max:
                    raise ValueError(f"{path}:{lineno}: z={zi} exceeds --z-max {z_max}")
                if ci > z_max:
                    raise ValueError(f"{path}:{lineno}: z_exp={ci} exceeds --z-max {z_max}")
                z.append(zi)
                c.append(ci)
                if ig is not None:
                    g.append(row[ig].strip())
        except csv.Error as e:
            raise ValueError(f"{path}:{reader.line_num}: {e}") from None
    if not z:
        raise ValueError(f"{path}: no readings after the header")
    return np.array(z), np.array(c), (np.array(g) if group_column else None)


def _summary(fit: BeamFit) -> dict:
    out: dict = {}
    if isinstance(fit.model, dict):
        out["groups"] = {str(k): m.params() for k, m in fit.model.items()}
    else:
        out.update(fit.model.params())
    out.update(loglik=fit.loglik, n=fit.n, n_iter=fit.n_iter, converged=fit.converged)
    return out


def marginal_density(model: BeamMixture, z_grid: np.ndarray, z_exp: np.ndarray) -> np.ndarray:
    """p(z) = mean_i p(z | z*_i) over the empirical z*, with the z* binned at sigma_hit / 4
    (each bin represented by the mean of its z*, weighted by its count)."""
    c = np.asarray(z_exp, dtype=float)
    width = model.sigma_hit / 4.0
    k = np.floor(c / width).astype(np.int64)
    uk, inv, cnt = np.unique(k, return_inverse=True, return_counts=True)
    mean_c = np.bincount(inv.ravel(), weights=c) / cnt
    out = np.zeros(z_grid.size)
    for lo in range(0, mean_c.size, 256):
        sl = slice(lo, lo + 256)
        out += (model.pdf(z_grid[:, None], mean_c[None, sl]) * cnt[None, sl]).sum(axis=1)
    return out / c.size


def plot_beam_fit(path: Path, z: np.ndarray, z_exp: np.ndarray, model: BeamMixture,
                  true: BeamMixture | None = None, title: str = "Beam model fit") -> Path:
    """PNG: histogram of z with the fitted marginal density (left) and of z - z* with the
    fitted density of z - z* (right)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    R, w = model.range_max, model.max_width
    nb = int(math.ceil(R / w))
    step = w * max(1, int(math.ceil(nb / 800)))
    edges = np.unique(np.clip(R - step * np.arange(int(math.ceil(R / step)) + 1)[::-1], 0, R))
    zg = np.unique(np.r_[np.linspace(0, R, 1500), np.linspace(R - w, R, 50), R - w - 1e-9])
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.6))
    ax = axes[0]
    ax.hist(z, bins=edges, density=True, color="0.75", label=f"readings (n={z.size})")
    ax.plot(zg, marginal_density(model, zg, z_exp), "C3", lw=1.2, label="fitted density")
    if true is not None:
        ax.plot(zg, marginal_density(true, zg, z_exp), "k--", lw=0.8, label="true density")
    ax.set_yscale("log")
    ax.set_xlabel("range z [m]")
    ax.set_ylabel("density")
    ax.set_title("z, density averaged over the empirical z*")
    ax.legend(fontsize=8)
    ax = axes[1]
    s = model.sigma_hit
    lo, hi = -max(8 * s, 0.5), max(8 * s, 0.5)
    d = z - z_exp
    sel = (d > lo) & (d < hi)
    dg = np.linspace(lo, hi, 600)
    c = z_exp if z_exp.size <= 2000 else np.random.default_rng(1).choice(z_exp, 2000, replace=False)
    zz = np.clip(c[None, :] + dg[:, None], 0, R)
    inside = (c[None, :] + dg[:, None] >= 0) & (c[None, :] + dg[:, None] <= R)
    dens = np.where(inside, model.pdf(zz, c[None, :]), 0.0).mean(axis=1)
    ax.hist(d[sel], bins=120, range=(lo, hi), density=False, color="0.75",
            weights=np.full(sel.sum(), 1.0 / (z.size * (hi - lo) / 120)), label="z - z*")
    ax.plot(dg, dens, "C3", lw=1.2, label="fitted density")
    ax.set_xlabel("z - z* [m]")
    ax.set_title(f"near the expected range: sigma_hit={s:.4g}")
    ax.legend(fontsize=8)
    fig.suptitle(title)
    return save_png(fig, path)


def format_table(rows: list[tuple[str, list]], header: list[str]) -> str:
    """Plain-text table: rows of (name, values)."""
    cols = [header] + [[name] + [f"{v:.4f}" if isinstance(v, float) else str(v) for v in vals]
                       for name, vals in rows]
    widths = [max(len(r[i]) for r in cols) for i in range(len(header))]
    lines = ["  ".join(c.rjust(wd) if i else c.ljust(wd) for i, (c, wd) in enumerate(zip(r, widths)))
             for r in cols]
    lines.insert(1, "  ".join("-" * wd for wd in widths))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.z_max) and args.z_max > 0):
        raise ValueError(f"--z-max: must be a finite number > 0, got {args.z_max}")
    from slam.commands._common import check_output_file, reading

    check_output_file(args.plot, "--plot")
    with reading(args.csv, "--csv"):
        z, c, g = read_csv(args.csv, args.z_max, args.groups)
    fit = BeamMixture.fit(z, c, args.z_max, groups=g, tol=args.tol, max_iter=args.max_iter,
                          max_width=args.max_width)
    summary = _summary(fit)
    if args.json:
        print(json.dumps(summary))
    else:
        models = fit.model if isinstance(fit.model, dict) else {"fit": fit.model}
        keys = ["z_hit", "z_short", "z_max", "z_rand", "sigma_hit", "lambda_short"]
        print(format_table([(k, [float(m.params()[k]) for m in models.values()]) for k in keys],
                           ["parameter"] + [str(k) for k in models]))
        print(f"readings {fit.n}, log-likelihood {fit.loglik:.6g}, EM iterations {fit.n_iter}, "
              f"converged {fit.converged}")
    if args.plot is not None:
        model = fit.model if not isinstance(fit.model, dict) else None
        if model is None:  # one plot of the largest group
            labels, counts = np.unique(g, return_counts=True)
            big = labels[np.argmax(counts)]
            model = fit.model[big.item() if hasattr(big, "item") else big]
            sel = g == big
            z, c = z[sel], c[sel]
        out = plot_beam_fit(args.plot, z, c, model, title=f"{args.csv.name}: beam model fit")
        if not args.json:
            print(f"wrote {out}")
    return 0
