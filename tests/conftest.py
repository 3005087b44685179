"""Shared fixtures for the model-layer tests: the robots/ folder, loaded robots, and an
independent hand-derived model of the two-link arm (Table 1 of the paper)."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mbctl.robot import Robot


# ---------------------------------------------------------------- the default run and --all
def pytest_addoption(parser):
    parser.addoption("--all", action="store_true", default=False,
                     help="run every test, the ones marked slow too (CI and the README's test command do); "
                          "without it, pyproject's addopts deselect them (-m \"not slow\")")


def pytest_configure(config):
    # pyproject's addopts give -m "not slow" (the fast default run); --all drops exactly that
    # default, so that `pytest --all` is the whole suite. Any other -m is the user's and stays.
    if config.getoption("--all") and config.option.markexpr.strip() == "not slow":
        config.option.markexpr = ""

ROBOTS = Path(__file__).resolve().parent.parent / "robots"
G = 9.81  # Pinocchio's default gravity magnitude [m/s^2], along world -z


@dataclass(frozen=True)
class TwoLinkHand:
    """The two-link arm derived by hand with Lagrange's equations (no Pinocchio).

    Uniform slender rods along local +y (COM at l/2, I = m l^2 / 12 about the COM), a point
    tip mass at the end of link 2, rotor inertia Jm on joint A only, joint axes along z,
    the arm along world +y at q = 0. Table 1 values; joint_B damping from the sidecar.
    """

    m1: float = 0.050
    m2: float = 0.021
    l1: float = 0.170
    l2: float = 0.155
    Jm: float = 2.7e-5
    ks: float = 0.1772
    m_tip: float = 0.250
    d_B: float = 2.0e-4  # sidecar assumption, N m s/rad

    def M(self, q) -> np.ndarray:
        m1, m2, l1, l2, mt = self.m1, self.m2, self.l1, self.l2, self.m_tip
        I1, I2 = m1 * l1**2 / 12, m2 * l2**2 / 12
        c2 = np.cos(q[1])
        m11 = (
            self.Jm + I1 + m1 * (l1 / 2) ** 2
            + I2 + m2 * (l1**2 + (l2 / 2) ** 2 + 2 * l1 * (l2 / 2) * c2)
            + mt * (l1**2 + l2**2 + 2 * l1 * l2 * c2)
        )
        m12 = I2 + m2 * ((l2 / 2) ** 2 + l1 * (l2 / 2) * c2) + mt * (l2**2 + l1 * l2 * c2)
        m22 = I2 + m2 * (l2 / 2) ** 2 + mt * l2**2
        return np.array([[m11, m12], [m12, m22]])

    def tip_x(self, q) -> float:
        """R_z(q) (0, l, 0) = (-l sin q, l cos q, 0): the arm along +y at q = 0."""
        return -(self.l1 * np.sin(q[0]) + self.l2 * np.sin(q[0] + q[1]))

    def dtip_x(self, q) -> np.ndarray:
        c1, c12 = np.cos(q[0]), np.cos(q[0] + q[1])
        return np.array([-(self.l1 * c1 + self.l2 * c12), -self.l2 * c12])

    @property
    def K(self) -> np.ndarray:
        return np.diag([0.0, self.ks])

    @property
    def D(self) -> np.ndarray:
        return np.diag([0.0, self.d_B])

    @property
    def P(self) -> np.ndarray:
        return np.array([[1.0], [0.0]])

    def state_space(self, q0):
        """(Ac, Bc, Cc) of x = [q - q0; q'] about the equilibrium q0 (g = 0, spring at rest)."""
        Minv = np.linalg.inv(self.M(q0))
        Z, I = np.zeros((2, 2)), np.eye(2)
        Ac = np.block([[Z, I], [-Minv @ self.K, -Minv @ self.D]])
        Bc = np.vstack([np.zeros((2, 1)), Minv @ self.P])
        Cc = np.hstack([self.dtip_x(q0), np.zeros(2)])[None, :]
        return Ac, Bc, Cc


def planar_chain_mass_matrix(q, masses, lengths, m_tip, armature):
    """Independent M(q) of a planar chain of uniform rods (axes z, along +y at q = 0):
    sum over bodies of m Jv^T Jv + I Jw^T Jw, written without Pinocchio."""
    n = len(q)
    phi = np.cumsum(q)
    e_dot = lambda a: np.array([-np.cos(a), -np.sin(a)])  # d/dphi of (-sin, cos)
    M = np.diag(np.asarray(armature, float))
    for i in range(n):
        Jv = np.zeros((2, n))
        for k in range(i + 1):  # joint k moves every point beyond it
            for j in range(k, i):
                Jv[:, k] += lengths[j] * e_dot(phi[j])
            Jv[:, k] += lengths[i] / 2 * e_dot(phi[i])
        Jw = np.array([1.0 if k <= i else 0.0 for k in range(n)])
        M += masses[i] * Jv.T @ Jv + masses[i] * lengths[i] ** 2 / 12 * np.outer(Jw, Jw)
    Jt = np.zeros((2, n))
    for k in range(n):
        for j in range(k, n):
            Jt[:, k] += lengths[j] * e_dot(phi[j])
    return M + m_tip * Jt.T @ Jt


@pytest.fixture
def robots_dir() -> Path:
    return ROBOTS


@pytest.fixture
def twolink() -> Robot:
    """A fresh two-link Robot (function scope: tests may mutate K, D)."""
    return Robot.load(ROBOTS / "twolink.urdf")


@pytest.fixture
def threelink() -> Robot:
    return Robot.load(ROBOTS / "threelink.urdf")


@pytest.fixture
def hand() -> TwoLinkHand:
    return TwoLinkHand()


@pytest.fixture
def gravity_twolink(tmp_path) -> Robot:
    """The two-link arm turned into a vertical-plane arm: joint axes along world x, so
    gravity (-z) acts in the plane of motion. Same masses, lengths and sidecar."""
    text = (ROBOTS / "twolink.urdf").read_text()
    assert text.count('<axis xyz="0 0 1"/>') == 2
    urdf = tmp_path / "vertical.urdf"
    urdf.write_text(text.replace('<axis xyz="0 0 1"/>', '<axis xyz="1 0 0"/>'))
    shutil.copy(ROBOTS / "twolink.toml", tmp_path / "vertical.toml")
    return Robot.load(urdf)


PLUGIN = ROBOTS.parent / "examples" / "lqr_plugin"
COST_PLUGIN = ROBOTS.parent / "examples" / "cost_plugin"


def _pip_install(path: Path, *extra: str):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", *extra, "-e", str(path)],
                          capture_output=True, text=True, timeout=600)


def _installed_plugin(path: Path, dist: str, registry):
    """pip-install (editable) the example plugin at ``path`` into the test environment
    unless this checkout's copy already is; yield; uninstall it at the end if it was
    installed here (an installed plugin is imported by every command)."""
    import importlib
    import subprocess
    import sys
    from importlib.metadata import PackageNotFoundError, distribution

    try:
        installed = str(path) in (distribution(dist).read_text("direct_url.json") or "")
    except PackageNotFoundError:
        installed = False
    if not installed:
        proc = _pip_install(path, "--no-build-isolation")
        if proc.returncode != 0:  # an old setuptools without bdist_wheel: build it isolated
            proc = _pip_install(path)
        assert proc.returncode == 0, proc.stderr[-2000:]
        # the editable install's .pth runs at interpreter start-up: this process imports
        # the plugin from its source folder (subprocesses and Dask workers through the .pth)
        sys.path.insert(0, str(path))
        importlib.invalidate_caches()
        import mbctl._util as util

        util._ENTRY_POINTS = None  # read the entry points again
        registry._discovered = False
    yield path
    if not installed:
        subprocess.run([sys.executable, "-m", "pip", "uninstall", "-y", "-q", dist],
                       capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="session")
def lqr_plugin() -> Path:
    """examples/lqr_plugin, pip-installed (editable) for the session: the controller plugin
    contract from outside the package (see _installed_plugin)."""
    from mbctl.controllers import CONTROLLERS

    yield from _installed_plugin(PLUGIN, "mbctl-lqr", CONTROLLERS)


@pytest.fixture(scope="session")
def cost_plugin() -> Path:
    """examples/cost_plugin, pip-installed (editable) for the session: the cost-term plugin
    contract from outside the package (see _installed_plugin)."""
    from mbctl.costs import COSTS

    yield from _installed_plugin(COST_PLUGIN, "mbctl-tipspeed", COSTS)


@pytest.fixture(scope="session")
def dask_cluster() -> str:
    """One embedded local Dask cluster of two single-threaded workers (mbctl._localcluster,
    the one `mbctl sweep` starts), shared by the sweep tests of the whole session: its
    address, for run_sweep(scheduler=...) and `mbctl sweep --scheduler`."""
    from mbctl._localcluster import local_cluster

    with local_cluster(2) as address:
        yield address
