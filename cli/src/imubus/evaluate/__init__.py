"""`imubus eval`: recordings with ground truth through any set of registered fusion algorithms."""

from .cli import add_parser

__all__ = ["add_parser"]
