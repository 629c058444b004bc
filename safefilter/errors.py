"""Every exception the toolkit raises, each naming the bad value and the fix.

All of them derive from :class:`SafeFilterError`; those caused by a bad argument
also derive from :class:`ValueError` so that ``except ValueError`` catches them.
"""

from __future__ import annotations


class SafeFilterError(Exception):
    """Base class of every error raised by ``safefilter``."""


class NotControlAffineError(SafeFilterError, ValueError):
    """The dynamics are not of the form x_dot = f(x) + g(x) u."""


class RelativeDegreeError(SafeFilterError, ValueError):
    """The safety index does not have relative degree one (L_g phi is identically zero)."""


class IndexDefinitionError(SafeFilterError, ValueError):
    """The safety index expression is malformed (wrong shape, free symbols, no state dependence)."""


class InputShapeError(SafeFilterError, ValueError):
    """A numeric argument of a filter call has the wrong shape."""


class NonFiniteInputError(SafeFilterError, ValueError):
    """A numeric argument of a filter call holds NaN or inf."""


class UndefinedIndexError(SafeFilterError, ValueError):
    """phi or one of its derivatives is not finite at the given state (e.g. d = 0)."""


class EmptyControlSetError(SafeFilterError, ValueError):
    """No control satisfies the control bounds and the state-dependent input constraints."""


class ConfigurationError(SafeFilterError, ValueError):
    """A filter or system was configured with an invalid parameter."""


class SolverError(SafeFilterError, RuntimeError):
    """The QP routine failed to terminate; this is a bug, never a silent result."""


class CodegenError(SafeFilterError, RuntimeError):
    """A filter could not be generated, compiled or loaded as C."""


class CompileFailedError(CodegenError):
    """The C compiler ran but rejected the generated code."""


class CompilerNotFoundError(CodegenError):
    """No C compiler was found; the uncompiled filter (or the NumPy world) still works."""


class InputTypeError(SafeFilterError, ValueError, TypeError):
    """A numeric argument of a filter call is not real numbers (complex, strings, objects)."""
