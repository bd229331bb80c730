"""Sparse continuous-time batch solver: residual groups with analytic Jacobian blocks, banded normal
equations with a dense border (Schur complement) and eliminated nuisance blocks, dogleg /
Levenberg-Marquardt, covariance, implicit gradients. See docs/solver.md."""
from ekalibr_torch.optim._costs import AccelCost as AccelCost
from ekalibr_torch.optim._bias import BiasRandomWalk as BiasRandomWalk
from ekalibr_torch.optim._bias import bias_interpolation as bias_interpolation
from ekalibr_torch.optim._bias import bias_knot_count as bias_knot_count
from ekalibr_torch.optim._generic_costs import AutoDiffCost as AutoDiffCost
from ekalibr_torch.optim._costs import Cost as Cost
from ekalibr_torch.optim._costs import GyroCost as GyroCost
from ekalibr_torch.optim._generic_costs import KnotRegularization as KnotRegularization
from ekalibr_torch.optim._costs import Linearization as Linearization
from ekalibr_torch.optim._costs import PositionCost as PositionCost
from ekalibr_torch.optim._generic_costs import PriorCost as PriorCost
from ekalibr_torch.optim._costs import SO3Cost as SO3Cost
from ekalibr_torch.optim._covariance import Covariance as Covariance
from ekalibr_torch.optim._covariance import ResidualStats as ResidualStats
from ekalibr_torch.optim._covariance import estimate_covariance as estimate_covariance
from ekalibr_torch.optim._covariance import residual_statistics as residual_statistics
from ekalibr_torch.optim._sandwich import BatchCovariance as BatchCovariance
from ekalibr_torch.optim._sandwich import batch_covariance as batch_covariance
from ekalibr_torch.optim._linear import Factorization as Factorization
from ekalibr_torch.optim._linear import NormalEquations as NormalEquations
from ekalibr_torch.optim._problem import Problem as Problem
from ekalibr_torch.optim._robust import CauchyLoss as CauchyLoss
from ekalibr_torch.optim._robust import HuberLoss as HuberLoss
from ekalibr_torch.optim._robust import irls_weights as irls_weights
from ekalibr_torch.optim._solver import Solution as Solution
from ekalibr_torch.optim._solver import SolverConfig as SolverConfig
from ekalibr_torch.optim._solver import SolveSummary as SolveSummary
from ekalibr_torch.optim._solver import solve as solve
from ekalibr_torch.optim._variables import KnotVariable as KnotVariable
from ekalibr_torch.optim._visual import VisualProjectionCost as VisualProjectionCost
from ekalibr_torch.optim._variables import NuisanceBlocks as NuisanceBlocks
from ekalibr_torch.optim._variables import RnKnots as RnKnots
from ekalibr_torch.optim._variables import S2Var as S2Var
from ekalibr_torch.optim._variables import SO3Knots as SO3Knots
from ekalibr_torch.optim._variables import SO3Var as SO3Var
from ekalibr_torch.optim._variables import TimeOffsetVar as TimeOffsetVar
from ekalibr_torch.optim._variables import Values as Values
from ekalibr_torch.optim._variables import Variable as Variable
from ekalibr_torch.optim._variables import VectorVar as VectorVar
from ekalibr_torch.optim._variables import s2_basis as s2_basis

__all__ = [
    "VisualProjectionCost",
    "AccelCost", "AutoDiffCost", "Cost", "GyroCost", "KnotRegularization", "Linearization", "PositionCost",
    "PriorCost", "SO3Cost", "BatchCovariance", "batch_covariance", "Covariance", "ResidualStats", "estimate_covariance", "residual_statistics",
    "Factorization", "NormalEquations", "Problem", "CauchyLoss", "HuberLoss", "irls_weights", "Solution",
    "SolverConfig", "SolveSummary", "solve", "KnotVariable", "NuisanceBlocks", "RnKnots", "S2Var", "SO3Knots",
    "SO3Var", "TimeOffsetVar", "Values", "Variable", "VectorVar", "s2_basis",
]
