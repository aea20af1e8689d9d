"""A simulated sonar ring in the simulated grid world (``slam.datasets.simulated``).

- ``sonar_ring``: K sonars evenly spaced on a ring of radius r, each pointing outwards
  (like the 16-sonar ring of a B21 / Pioneer), with one opening angle and range.
- ``default_sonar_model``: the beam mixture per incidence group that draws the readings
  (``factors.sonar.IncidenceBeamModel``). The values are illustrative, not measured on any
  sonar: head-on echoes are sharp, oblique ones wider with more short readings, and at grazing
  incidence (specular reflection away from the transducer) half the readings are max range;
  short readings (cross-talk, near-field echoes) fall mostly within ~0.3 m.
- ``sonar_world``: a small ``room_world`` (12 x 9 m, 0.1 m cells): its walls lie within the
  sonar's range from the corridor, so most cones meet a surface.
- ``draw_sweeps``: more sweeps at the same poses (data for EM).
- ``simulate_sonar``: poses along the corridor loop, noisy odometry, the cones' expected ranges
  and incidence angles (``factors.raycast.cast_cones``) and readings drawn from the model.

Everything is reproducible from ``seed``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from factors.validate import as_finite, positive_scalar
from slam.datasets.simulated import GridWorld, loop_trajectory, odometry, room_world

# incidence groups (degrees): head-on, oblique, grazing
SONAR_EDGES_DEG = (0.0, 10.0, 30.0, 90.0)


@dataclass(frozen=True)
class SonarRing:
    """``poses`` (K, 3): each sonar's body-frame (x, y, axis angle); the cones' full
    ``opening`` angle (radians) and ``range_max`` (m)."""

    poses: np.ndarray
    opening: float
    range_max: float

    @property
    def angles(self) -> np.ndarray:
        return self.poses[:, 2]

    @property
    def offsets(self) -> np.ndarray:
        return self.poses[:, :2]


def sonar_ring(n: int = 16, radius: float = 0.2, opening: float = np.radians(25.0),
               range_max: float = 6.0) -> SonarRing:
    """``n`` sonars at angles 2 pi k / n on a ring of ``radius``, pointing outwards."""
    if int(n) != n or not 1 <= n <= 64:
        raise ValueError(f"n: expected an integer sonar count in 1..64, got {n!r}")
    r = float(radius)
    if not np.isfinite(r) or r < 0:
        raise ValueError(f"radius: must be >= 0, got {radius!r}")
    opening = positive_scalar("opening", opening)
    if opening >= np.pi:
        raise ValueError(f"opening: must be below pi, got {opening}")
    a = 2 * np.pi * np.arange(int(n)) / int(n)
    a = np.angle(np.exp(1j * a))  # (-pi, pi]
    return SonarRing(np.c_[r * np.cos(a), r * np.sin(a), a], opening,
                     positive_scalar("range_max", range_max))


def default_sonar_model(range_max: float = 6.0):
    """The simulator's per-incidence beam model (see module docstring; groups SONAR_EDGES_DEG)."""
    from factors.beam import BeamMixture
    from factors.sonar import IncidenceBeamModel
    R = positive_scalar("range_max", range_max)
    groups = (  # z_hit, z_short, z_max, z_rand, sigma_hit, lambda_short
        (0.70, 0.15, 0.05, 0.10, 0.03, 4.0),   # head-on
        (0.50, 0.20, 0.15, 0.15, 0.08, 3.0),   # oblique
        (0.20, 0.15, 0.50, 0.15, 0.15, 3.0),   # grazing: specular, the echo is often lost
    )
    return IncidenceBeamModel(tuple(np.radians(SONAR_EDGES_DEG)), tuple(
        BeamMixture(zh, zs, zm, zr, sigma_hit=s, lambda_short=lam, range_max=R)
        for zh, zs, zm, zr, s, lam in groups))


def sonar_world(seed: int = 0) -> GridWorld:
    """``room_world(seed)`` at 12 x 9 m, 2.4 m corridor, 0.1 m cells (see module docstring)."""
    return room_world(seed, size=(12.0, 9.0), resolution=0.1, corridor=2.4, n_rooms=2,
                      n_pillars=6, n_boxes=4)


@dataclass
class SimulatedSonar:
    """A simulated sonar run: true ``poses`` (N, 3), noisy ``odometry`` (N-1, 3) (and the true
    one), ``ranges`` (N, K) drawn from ``model``, the cones' ``expected`` ranges and
    ``incidence`` angles (N, K; NaN where nothing lies within range), the ``ring``, ``world``."""

    poses: np.ndarray
    odometry: np.ndarray
    ranges: np.ndarray
    expected: np.ndarray
    incidence: np.ndarray
    ring: SonarRing
    world: GridWorld
    model: object = None
    odometry_true: np.ndarray = field(repr=False, default=None)
    seed: int = 0

    @property
    def grid(self) -> tuple:
        return self.world.occupied, self.world.resolution, self.world.origin


def sonar_expected(world: GridWorld, poses: np.ndarray, ring: SonarRing
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Cone ranges and incidence angles (N, K) of the ring at ``poses``."""
    from factors.raycast import expected_cone_ranges
    return expected_cone_ranges((world.occupied, world.resolution, world.origin), poses,
                                ring.angles, ring.opening, ring.range_max,
                                sensor_offsets=ring.offsets, return_incidence=True)


def simulate_sonar(seed: int = 0, world: GridWorld | None = None, poses: np.ndarray | None = None,
                   ring: SonarRing | None = None, model=None, step: float = 0.1,
                   laps: float = 1.0, odometry_sigma=(0.02, 0.01, 0.01)) -> SimulatedSonar:
    """One sweep of the ring per pose along ``laps`` of the world's corridor loop (one pose every
    ``step`` m), readings drawn from ``model`` (default :func:`default_sonar_model`)."""
    world = sonar_world(seed) if world is None else world
    ring = sonar_ring() if ring is None else ring
    model = default_sonar_model(ring.range_max) if model is None else model
    if abs(model.range_max - ring.range_max) > 1e-12:
        raise ValueError(f"model: range_max {model.range_max} differs from the ring's {ring.range_max}")
    poses = loop_trajectory(world.loop, step=step, laps=laps) if poses is None else \
        as_finite("poses", poses, ndim=2)
    if poses.shape[1] != 3:
        raise ValueError(f"poses: expected (N, 3), got {poses.shape}")
    rng = np.random.default_rng(seed)
    z_exp, inc = sonar_expected(world, poses, ring)
    ranges = model.rvs(z_exp, inc, random_state=rng)
    true, noisy = odometry(poses, odometry_sigma, seed=int(rng.integers(2 ** 31)))
    return SimulatedSonar(poses, noisy, ranges, z_exp, inc, ring, world, model, true, seed)


def draw_sweeps(sim: SimulatedSonar, sweeps: int, seed: int = 0) -> np.ndarray:
    """``sweeps`` more sweeps of the ring at each of the run's poses (the robot stops and pings
    again): readings (sweeps, N, K) drawn from ``sim.model`` at the same cones."""
    if int(sweeps) != sweeps or sweeps < 1:
        raise ValueError(f"sweeps: must be an integer >= 1, got {sweeps!r}")
    shape = (int(sweeps),) + sim.expected.shape
    return sim.model.rvs(np.broadcast_to(sim.expected, shape), np.broadcast_to(sim.incidence, shape),
                         random_state=seed)


__all__ = ["draw_sweeps", "SonarRing", "sonar_ring", "default_sonar_model", "sonar_world", "SimulatedSonar",
           "sonar_expected", "simulate_sonar", "SONAR_EDGES_DEG"]
