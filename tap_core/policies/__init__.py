"""Policies behind one interface: the native TapPolicy, the authors' Qwen2.5-VL FAST VLA, and any
Python callable. See `base` for the `Policy` protocol, specs and the registry; `attribution`
for Grad-CAM over the interface. Importing this package does not import transformers (the Qwen
adapter imports it when a model is loaded)."""

from tap_core.policies.base import (
    EITHER,
    ENTRY_POINT_GROUP,
    GOALS,
    INSTRUCTION,
    KINDS,
    NEXT_OBS,
    AttributionSpec,
    AttributionUnavailable,
    Policy,
    PolicyInputError,
    PolicySpec,
    discover,
    is_spec,
    kinds,
    load_policy,
    parse_spec,
    register_kind,
)
from tap_core.policies.native import NativePolicy
from tap_core.policies.qwen import QwenFastPolicy
from tap_core.policies.user import CallablePolicy

__all__ = [
    "Policy", "AttributionSpec", "AttributionUnavailable", "PolicyInputError", "PolicySpec",
    "GOALS", "NEXT_OBS", "INSTRUCTION", "EITHER", "KINDS", "ENTRY_POINT_GROUP", "register_kind",
    "kinds", "is_spec", "parse_spec", "load_policy", "discover", "NativePolicy", "QwenFastPolicy",
    "CallablePolicy",
]
