"""Exception types. The CLI maps each to an exit code in one place (``lidar_fg.cli``)."""

from __future__ import annotations

from pathlib import Path


class LidarFgError(Exception):
    """Base class of every error this library raises on purpose."""

    exit_code = 1


class InputError(LidarFgError):
    """Bad input data: names the file, the frame (when known) and the problem."""

    exit_code = 2

    def __init__(self, problem: str, path: str | Path | None = None, frame: int | str | None = None):
        self.problem = problem
        self.path = Path(path) if path is not None else None
        self.frame = frame
        parts = []
        if self.path is not None:
            parts.append(str(self.path))
        if frame is not None:
            parts.append(f"frame {frame}")
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {problem}" if prefix else problem)


class ConfigError(LidarFgError):
    """An invalid configuration value or file."""

    exit_code = 3
