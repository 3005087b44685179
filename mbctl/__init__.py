"""mbctl: tip-tracking control of underactuated multibody chains.

Imports are lazy: ``import mbctl`` is cheap, and the heavy stack (Pinocchio, ProxSuite,
Rerun) is loaded by the module that needs it.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
