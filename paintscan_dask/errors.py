"""Exceptions: one base class, one subclass per kind of user error."""


class PaintscanError(Exception):
    """Base class of the errors paintscan reports to its users in one line."""


class ScanSetError(PaintscanError):
    """A scan set, or a file it names, is missing or malformed."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = " ".join(str(problem).split())  # one line, whatever a parser's message held
        super().__init__(f"{self.path}: {self.problem}")


class ChoiceError(PaintscanError, ValueError):
    """A value that is not one of the names a function accepts."""


class ArchiveError(PaintscanError):
    """An archive is missing, incomplete, locked or of the wrong layout."""


class RegistrationError(PaintscanError):
    """A direction could not be registered to the reference."""


class StageError(PaintscanError):
    """A stage stopped on its data, its parameters or its surroundings (disk, memory): the user can act."""

    def __init__(self, stage: str, problem: str):
        self.stage = stage
        super().__init__(f"stage {stage}: {' '.join(str(problem).split())}")


class InternalError(Exception):
    """A stage failed on what can only be a bug; the traceback is in the run log."""

    def __init__(self, stage: str, log_path, cause: BaseException):
        self.stage, self.log_path = stage, str(log_path)
        super().__init__(f"stage {stage} failed on a bug in paintscan ({type(cause).__name__}: {cause}); "
                         f"the traceback is in {self.log_path}; please report it with that file")


class ChartError(PaintscanError):
    """A test-chart scan in which the chart (a slanted edge, a checkerboard) cannot be found or measured."""
