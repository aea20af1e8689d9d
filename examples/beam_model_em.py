"""Beam range-finder model: simulate readings, learn the intrinsic parameters back by EM.

factors.beam.BeamMixture is p(z | z*) of Thrun, Burgard & Fox, table 6.1 / eq. 6.12
(hit + short + max + rand).  ``rvs`` draws readings for known expected ranges z* (in a real
log: ray casting in a map at the SLAM poses); ``BeamMixture.fit`` is learn_intrinsic_parameters
(table 6.2), EM through factors.mixture.log_mixture.

    python examples/beam_model_em.py [--plot out.png]
"""
import argparse

import numpy as np

from factors.beam import BeamMixture

parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--plot", help="save histogram + fitted density at z* = 5 m to this PNG")
parser.add_argument("--n", type=int, default=100_000, help="number of readings")
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()

truth = BeamMixture(z_hit=0.7, z_short=0.15, z_max=0.05, z_rand=0.1, sigma_hit=0.15,
                    lambda_short=0.4, range_max=10.0)
rng = np.random.default_rng(args.seed)
z_exp = rng.choice(np.arange(1.0, 10.0), size=args.n)  # expected ranges 1, 2, ..., 9 m
z = truth.rvs(z_exp, random_state=rng)

start = BeamMixture(z_hit=0.25, z_short=0.25, z_max=0.25, z_rand=0.25, sigma_hit=0.5,
                    lambda_short=1.0, range_max=10.0)
fit = BeamMixture.fit(z, z_exp, range_max=10.0, init=start)
model = fit.model
print(f"{args.n} readings, EM: {fit.n_iter} iterations, converged={fit.converged}")
print(f"{'parameter':14s} {'true':>8s} {'fitted':>8s}")
for name in ["z_hit", "z_short", "z_max", "z_rand", "sigma_hit", "lambda_short"]:
    print(f"{name:14s} {getattr(truth, name):8.4f} {getattr(model, name):8.4f}")
print(f"mean log-likelihood per reading: true {truth.logpdf(z, z_exp).mean():.5f}, "
      f"fitted {model.logpdf(z, z_exp).mean():.5f}")

if args.plot:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    sel = z[z_exp == 5.0]
    grid = np.linspace(0, 10, 2001)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(sel, bins=200, range=(0, 10), density=True, color="0.75", label=f"{sel.size} readings, z* = 5 m")
    ax.plot(grid, truth.pdf(grid, 5.0), "k--", lw=1, label="true p(z | z*)")
    ax.plot(grid, model.pdf(grid, 5.0), "tab:red", lw=1, label="EM fit")
    ax.set_xlabel("z [m]"), ax.set_ylim(0, 1.2 * truth.pdf(5.0, 5.0)), ax.legend()
    fig.savefig(args.plot, dpi=100)
    print(f"plot: {args.plot}")
