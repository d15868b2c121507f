"""What stands in for hardware: plants, populations, references, rollouts, experiments."""

from ._devices import configure_host_devices
from ._experiments import (
    EXPERIMENTS,
    PAPER_ACTUATORS,
    PAPER_FREQS_HZ,
    PAPER_GAMMAS,
    PAPER_STEPS_DEG,
    ExperimentResult,
    knob_experiment,
    sine_experiment,
    step_experiment,
    step_metrics,
    theta_experiment,
)
from ._hardware import SimulatedHardware
from ._plant import (
    DELAY_LINE_LEN,
    MAX_DELAY_TICKS,
    PWM_MODES,
    PlantModel,
    PlantParams,
    PlantState,
    delay,
    discretize,
    measure,
    sensor_noise,
    soft_limit,
    valve_input,
)
from ._plant import actuate as plant_actuate
from ._plant import core_step as plant_core_step
from ._plant import init as plant_init
from ._plant import step as plant_step
from ._population import (
    NAMED_ACTUATORS,
    FabricationSpread,
    named_actuators,
    plant_params,
    sample_population,
    trial_variation,
)
from ._references import Knob, Samples, Sine, Steps, batch_reference, knob, samples, sine, step, steps
from ._rollout import MAX_TICKS, TRACE_FIELDS, Trace, check_trace_memory, rollout, tick_count

__all__ = [
    "SimulatedHardware",
    "EXPERIMENTS",
    "PAPER_ACTUATORS",
    "PAPER_FREQS_HZ",
    "PAPER_GAMMAS",
    "PAPER_STEPS_DEG",
    "ExperimentResult",
    "knob_experiment",
    "sine_experiment",
    "step_experiment",
    "step_metrics",
    "theta_experiment",
    "DELAY_LINE_LEN",
    "MAX_DELAY_TICKS",
    "NAMED_ACTUATORS",
    "PWM_MODES",
    "MAX_TICKS",
    "TRACE_FIELDS",
    "FabricationSpread",
    "Knob",
    "PlantModel",
    "PlantParams",
    "PlantState",
    "Samples",
    "Sine",
    "Steps",
    "Trace",
    "batch_reference",
    "check_trace_memory",
    "configure_host_devices",
    "delay",
    "discretize",
    "knob",
    "measure",
    "named_actuators",
    "plant_actuate",
    "plant_core_step",
    "plant_init",
    "plant_params",
    "plant_step",
    "rollout",
    "sample_population",
    "samples",
    "sensor_noise",
    "sine",
    "soft_limit",
    "step",
    "steps",
    "tick_count",
    "trial_variation",
    "valve_input",
]
