"""The project's own exception types: each names what is wrong and what is allowed."""


class TapError(Exception):
    """Base class of every error the workbench raises on bad input."""


class ConfigError(TapError, ValueError):
    """A configuration value is out of range or of the wrong kind."""


class CheckpointError(TapError):
    """A checkpoint is missing, truncated, of another config, or not safetensors."""


class DataError(TapError):
    """Episodes or datasets on disk are missing, malformed or inconsistent."""


class SimError(TapError):
    """The simulator was asked for something it cannot do (unknown task, bad perturbation)."""


class LabelStoreError(TapError):
    """The results / label store refused a request (bad label, newer schema, ...)."""


class AnalysisError(TapError):
    """An analysis request is invalid (frame out of range, unknown layer, ...)."""
