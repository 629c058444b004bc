"""safefilter: safety indices, Lie derivatives and safety filters on CasADi.

Write phi(x, o) for a control-affine system; the toolkit derives L_f phi and L_g phi,
and each filter projects a reference control onto the controls that keep phi
decreasing, reporting exactly when no such control exists.
"""

from .clf import CLF, QuadraticCost
from .codegen import CompiledFilter
from .errors import (
    CodegenError,
    CompileFailedError,
    CompilerNotFoundError,
    ConfigurationError,
    EmptyControlSetError,
    IndexDefinitionError,
    InputShapeError,
    InputTypeError,
    NonFiniteInputError,
    NotControlAffineError,
    RelativeDegreeError,
    SafeFilterError,
    SolverError,
    UndefinedIndexError,
)
from .filters import (
    CBF,
    SSA,
    AdaptedSSA,
    LinearCBF,
    ProbabilisticShield,
    SafetyFilter,
    linear_barrier,
)
from .index import SafetyIndex
from .predictive import Backup, PredictiveFilter, PredictiveResult
from .qp import Constraints
from .result import BoundLabel, Conflict, FilterResult, RowLabel, RowLayout
from .rollout import Rollout
from .state_index import StateIndex
from .systems import ControlAffineSystem, ObstacleModel

__version__ = "0.1.0"

__all__ = [
    "CBF",
    "CLF",
    "QuadraticCost",
    "Backup",
    "BoundLabel",
    "CodegenError",
    "Conflict",
    "CompileFailedError",
    "CompilerNotFoundError",
    "CompiledFilter",
    "SSA",
    "AdaptedSSA",
    "ConfigurationError",
    "Constraints",
    "ControlAffineSystem",
    "EmptyControlSetError",
    "FilterResult",
    "IndexDefinitionError",
    "InputShapeError",
    "InputTypeError",
    "LinearCBF",
    "NonFiniteInputError",
    "NotControlAffineError",
    "ObstacleModel",
    "PredictiveFilter",
    "PredictiveResult",
    "Rollout",
    "ProbabilisticShield",
    "RelativeDegreeError",
    "SafeFilterError",
    "SafetyFilter",
    "SafetyIndex",
    "SolverError",
    "StateIndex",
    "RowLabel",
    "RowLayout",
    "linear_barrier",
    "UndefinedIndexError",
]
