"""What stands in for hardware: plants, populations, references, rollouts, experiments."""

from ._devices import configure_host_devices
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
from ._plant import init as plant_init
from ._plant import step as plant_step
from ._population import (
    A1_IDENTIFIED,
    A2_IDENTIFIED,
    B_IDENTIFIED,
    NAMED_ACTUATORS,
    FabricationSpread,
    named_actuators,
    nominal_plant,
    plant_params,
    sample_population,
    trial_variation,
)
from ._references import Knob, Samples, Sine, Steps, batch_reference, knob, samples, sine, step, steps
from ._rollout import TRACE_FIELDS, Trace, rollout

__all__ = [
    "A1_IDENTIFIED",
    "A2_IDENTIFIED",
    "B_IDENTIFIED",
    "DELAY_LINE_LEN",
    "MAX_DELAY_TICKS",
    "NAMED_ACTUATORS",
    "PWM_MODES",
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
    "configure_host_devices",
    "delay",
    "discretize",
    "knob",
    "measure",
    "named_actuators",
    "nominal_plant",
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
    "trial_variation",
    "valve_input",
]

from ._experiments import (  # noqa: E402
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

__all__ += [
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
]
