"""The operator REST API of the live daemon (see docs/operations.md)."""

from daemon.api.app import create_api
from daemon.api.overrides import OverrideError, OverridesBody, validate_overrides

__all__ = ["OverrideError", "OverridesBody", "create_api", "validate_overrides"]
