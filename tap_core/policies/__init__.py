"""Policies behind one interface: the native TapPolicy, the authors' Qwen2.5-VL FAST VLA, and any
Python callable. See `base` for the `Policy` protocol and the registry, `spec` for `PolicyRef`
(the one parser of a policy reference, and its trust rule), `attribution` for Grad-CAM over the
interface.

Names are imported on first use (PEP 562), so `tap_core.policies.spec` comes without torch and
nothing here imports transformers until a Qwen model is loaded."""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    **dict.fromkeys(("EITHER", "ENTRY_POINT_GROUP", "GOALS", "INSTRUCTION", "KINDS", "NEXT_OBS",
                     "AttributionSpec", "AttributionUnavailable", "Policy", "PolicyInputError",
                     "discover", "exclusive", "kinds", "load_policy", "register_kind"),
                    "tap_core.policies.base"),
    "PolicyRef": "tap_core.policies.spec", "code_allowed": "tap_core.policies.spec",
    "NativePolicy": "tap_core.policies.native", "QwenFastPolicy": "tap_core.policies.qwen",
    "CallablePolicy": "tap_core.policies.user",
    "RemotePolicy": "tap_core.policies.remote", "RemoteError": "tap_core.policies.remote",
    "PolicyServer": "tap_core.policies.serve",
}
__all__ = sorted(_WHERE)

def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'tap_core.policies' has no attribute {name!r}")
    value = getattr(importlib.import_module(_WHERE[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
