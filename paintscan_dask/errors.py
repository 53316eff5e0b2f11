"""Exceptions: one base class, one subclass per kind of user error."""


class PaintscanError(Exception):
    """Base class of the errors paintscan reports to its users in one line."""


class ScanSetError(PaintscanError):
    """A scan set, or a file it names, is missing or malformed."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class ArchiveError(PaintscanError):
    """An archive is missing, incomplete, locked or of the wrong layout."""


class RegistrationError(PaintscanError):
    """A direction could not be registered to the reference."""
