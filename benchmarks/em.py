"""Benchmark: EM learning of the beam-model parameters (Thrun et al. table 6.2) on 1 M readings,
vs direct maximum likelihood with scipy.optimize (L-BFGS-B on the same log-likelihood).

    .venv/bin/python benchmarks/em.py [--n 1000000] [--seed 0]

Rows: EM with SQUAREM acceleration (the default of BeamMixture.fit), plain EM (accelerate=False),
and scipy.optimize.minimize over (3 weight logits, log sigma_hit, log lambda_short) with
numerical gradients, started from the same initial guess. Target: EM < 2 s on 1 M readings.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.optimize import minimize

from factors.beam import BeamMixture

TRUE = BeamMixture(z_hit=0.7, z_short=0.1, z_max=0.05, z_rand=0.15, sigma_hit=0.1,
                   lambda_short=0.5, range_max=10.0)
KEYS = ("z_hit", "z_short", "z_max", "z_rand", "sigma_hit", "lambda_short")


def simulate(n: int, seed: int):
    rng = np.random.default_rng(seed)
    c = rng.uniform(0.3, TRUE.range_max, n)
    c[: n // 20] = TRUE.range_max
    return TRUE.rvs(c, random_state=rng), c


def scipy_mle(z, c, R, init: BeamMixture):
    """Direct maximum likelihood: minimise -sum log p over unconstrained parameters."""
    def unpack(v):
        w = np.exp(np.r_[0.0, v[:3]])
        w /= w.sum()
        return BeamMixture(*w, sigma_hit=float(np.exp(v[3])), lambda_short=float(np.exp(v[4])), range_max=R)

    w0 = init.weights
    v0 = np.r_[np.log(w0[1:] / w0[0]), np.log(init.sigma_hit), np.log(init.lambda_short)]
    n_eval = [0]

    def f(v):
        n_eval[0] += 1
        return -float(unpack(v).logpdf(z, c).sum()) / z.size

    res = minimize(f, v0, method="L-BFGS-B", options=dict(maxiter=500, ftol=1e-12, gtol=1e-8))
    return unpack(res.x), n_eval[0], res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    z, c = simulate(args.n, args.seed)
    R = TRUE.range_max
    BeamMixture.fit(z[:10_000], c[:10_000], R)  # warm-up (imports, caches)

    rows = []
    for name, kw in (("EM + SQUAREM (BeamMixture.fit)", {}), ("EM, plain (accelerate=False)", dict(accelerate=False))):
        t0, c0 = time.perf_counter(), time.process_time()
        res = BeamMixture.fit(z, c, R, **kw)
        rows.append((name, time.perf_counter() - t0, time.process_time() - c0, res.model, res.loglik,
                     f"{res.n_iter} E-steps"))
    # the peer starts from EM's own initial guess (the default init of BeamMixture.fit)
    init = BeamMixture.fit(z, c, R, max_iter=1, tol=1e-300).model
    init0 = BeamMixture(0.7, 0.1, 0.1, 0.1, sigma_hit=init.sigma_hit, lambda_short=init.lambda_short, range_max=R)
    t0, c0 = time.perf_counter(), time.process_time()
    m, n_eval, res = scipy_mle(z, c, R, init0)
    rows.append(("scipy.optimize L-BFGS-B direct MLE (peer)", time.perf_counter() - t0, time.process_time() - c0,
                 m, float(m.logpdf(z, c).sum()), f"{n_eval} evals"))

    print(f"beam-model learning on {args.n} simulated readings (seed {args.seed}); truth: "
          + ", ".join(f"{k}={getattr(TRUE, k)}" for k in KEYS))
    t_peer = rows[-1][1]
    c_peer = rows[-1][2]
    hdr = f"{'method':42s} {'wall [s]':>9s} {'CPU [s]':>8s} {'vs peer (CPU)':>13s} {'log-lik':>14s} {'work':>12s}  " + \
        " ".join(f"{k:>12s}" for k in KEYS)
    print(hdr)
    print(f"{'truth':42s} {'':>9s} {'':>8s} {'':>13s} {TRUE.logpdf(z, c).sum():14.2f} {'':>12s}  "
          + " ".join(f"{getattr(TRUE, k):12.5f}" for k in KEYS))
    for name, t, cpu, model, ll, work in rows:
        print(f"{name:42s} {t:9.3f} {cpu:8.3f} {c_peer / cpu:12.1f}x {ll:14.2f} {work:>12s}  "
              + " ".join(f"{getattr(model, k):12.5f}" for k in KEYS))
    t_em = rows[0][1]
    print(f"target EM < 2 s on 1 M readings: {'met' if t_em < 2 and args.n >= 1_000_000 else 'MISSED'} "
          f"(wall {t_em:.2f} s, CPU {rows[0][2]:.2f} s; peer wall {t_peer:.1f} s)")


if __name__ == "__main__":
    main()
