"""mbctl: tip-tracking control of underactuated multibody chains.

Imports are lazy: ``import mbctl`` is cheap, and the heavy stack (Pinocchio, ProxSuite,
scipy, Rerun) is loaded by the module that needs it. The public API below is re-exported
on first use (PEP 562 ``__getattr__``): ``mbctl.Robot`` imports :mod:`mbctl.robot` then.
"""

from __future__ import annotations

import importlib
import importlib.util
import os as _os
import sys as _sys

# mbctl's matrices are small (a few states, horizons of ~100): a multi-threaded BLAS only
# adds thread wake-ups and, on a machine with few cores, threads spinning against the
# loop (an 18-state eig + Lyapunov solve took 12 ms with OpenBLAS's thread pool, 0.6 ms
# without; results are bit-identical). So BLAS runs single-threaded, unless the
# environment says otherwise (OPENBLAS_NUM_THREADS, or MBCTL_BLAS_THREADS for mbctl
# alone). This only takes effect when numpy is not yet imported; Dask workers inherit it.
if "numpy" not in _sys.modules:
    _os.environ.setdefault("OPENBLAS_NUM_THREADS", _os.environ.get("MBCTL_BLAS_THREADS", "1"))

__version__ = "0.1.0"

# public name -> the module that defines it
_EXPORTS = {
    # errors
    "MbctlError": "mbctl.errors",
    "ConfigError": "mbctl.errors",
    "RobotError": "mbctl.errors",
    # stage 1: the robot
    "Robot": "mbctl.robot",
    "Sidecar": "mbctl.sidecar",
    "JointSpec": "mbctl.sidecar",
    "OutputSpec": "mbctl.sidecar",
    "resolve_urdf": "mbctl.sources",
    "find_equilibrium": "mbctl.statics",
    # stages 2-5: the linear model, the velocity form, prediction, the QP
    "LinearModel": "mbctl.linear",
    "linearize": "mbctl.linear",
    "VelocityForm": "mbctl.velocity",
    "Prediction": "mbctl.costs",
    "CostTerm": "mbctl.costs",
    "register_cost": "mbctl.costs",
    "LinearFeedback": "mbctl.feedback",
    "MPCConfig": "mbctl.mpc",
    "BandConfig": "mbctl.mpc",
    "MPCController": "mbctl.mpc",
    "MPCQP": "mbctl.qp",
    # stage 6: reference models and trajectories
    "ErdConfig": "mbctl.references",
    "ReferenceModel": "mbctl.references",
    "make_reference": "mbctl.references",
    "Trajectory": "mbctl.trajectories",
    "make_trajectory": "mbctl.trajectories",
    # controllers and the plant
    "register": "mbctl.controllers",
    "PlantConfig": "mbctl.plant",
    "SensorConfig": "mbctl.plant",
    "EstimatorConfig": "mbctl.estimators",
    # studies
    "StudyConfig": "mbctl.study",
    "load_study": "mbctl.study",
    "study_from_dict": "mbctl.study",
    "run_study": "mbctl.study",
    "prepare": "mbctl.build",
    "analyze_study": "mbctl.preflight",
    "run_sweep": "mbctl.sweep",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        # a submodule, imported on first use: ``mbctl.simulate`` is the module
        # mbctl.simulate (the closed loop) before and after any ``import mbctl.simulate``,
        # as the import system binds it (no export may share a submodule's name)
        if not name.startswith("_") and importlib.util.find_spec(f"{__name__}.{name}") is not None:
            return importlib.import_module(f"{__name__}.{name}")
        raise AttributeError(f"module 'mbctl' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
