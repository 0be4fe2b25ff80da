"""The firmware's policy engine for the Gym side: the `xnav` package's ``Policy`` (act,
explain, pixel-level DeepSHAP, ``shap.Explanation``), re-exported so that code written
against ``xnav_gym.Policy`` keeps working. See ``xnav`` for the documentation."""
from xnav import Policy

__all__ = ["Policy"]
