"""The exceptions of depsim (raised by the extension module and the Python layer)."""

from __future__ import annotations

__all__ = ["ScenarioError", "SetupError", "SimulationError"]


class ScenarioError(ValueError):
    """A scenario value refused by the checks `depsim` applies to every scenario file.

    ``str(err)`` and ``err.message`` are the command line's one-line message (the key path,
    the value as written, what is allowed); ``err.path`` is the key path alone, for example
    ``"field.frequency"`` or ``"particles[0].radius"`` (empty for a TOML syntax error);
    ``err.line`` the line of the TOML text where known.
    """

    def __init__(self, message: str, path: str = "", line: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.path = path
        self.line = line


class SetupError(RuntimeError):
    """The simulation or field solve could not be set up for a valid scenario.

    ``kind`` is ``"input"`` where the command line exits with status 2 (the scenario asks for
    something the solver refuses: too much memory, an AC field in a flow run, ...) and
    ``"failed"`` where it exits with status 1 (a solve failed).
    """

    def __init__(self, message: str, kind: str = "failed") -> None:
        super().__init__(message)
        self.message = message
        self.kind = kind


class SimulationError(RuntimeError):
    """A step failed (a solver did not converge, a particle moved too far in one step).

    ``step`` is the step that failed (1-based), ``phase`` the stage ("potential", "stokes",
    "dlm", "motion", ...), ``iterations`` and ``residual`` the solver's where known. The
    simulation's state is then that of a step half done: its record and state stay readable,
    and a further step raises RuntimeError.
    """

    def __init__(
        self,
        step: int,
        phase: str,
        iterations: int | None,
        residual: float | None,
        message: str,
    ) -> None:
        super().__init__(f"step {step}, {phase}: {message}")
        self.step = step
        self.phase = phase
        self.iterations = iterations
        self.residual = residual
        self.message = message
