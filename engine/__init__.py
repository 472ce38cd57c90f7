"""gimbal-mc engine: the beta gimbal plant, sensitivity models, control law, fast batch
integrator and an independent reference model. Pure numerics: no files, no network.

Public API: :func:`simulate`, :func:`trajectory`, :func:`predict` (metrics from the
sensitivities, see :func:`prediction_basis`), :class:`Parameters`,
:func:`load_preset`, :class:`SimOptions`, :class:`ParameterError`.
"""

from gimbal_mc.engine.metrics import METRIC_NAMES, STATUS_NAMES
from gimbal_mc.engine.params import (FRICTION_NAMES, PARAMETER_NAMES, PRESETS, SENSITIVITY_PARAMS, ParameterError,
                           Parameters, SimOptions, load_preset, make_options, preset_document)
from gimbal_mc.engine.simulate import simulate, simulate_with_trajectories, trajectory, warmup
from gimbal_mc.engine.predict import PREDICTED_METRICS, predict, prediction_basis

__all__ = [
    "simulate", "simulate_with_trajectories", "trajectory", "warmup", "Parameters", "SimOptions", "ParameterError", "load_preset", "make_options",
    "preset_document", "PRESETS", "PARAMETER_NAMES", "FRICTION_NAMES", "SENSITIVITY_PARAMS", "METRIC_NAMES",
    "STATUS_NAMES", "predict", "prediction_basis", "PREDICTED_METRICS",
]
