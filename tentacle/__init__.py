"""Many soft segments acting as one tentacle: its description, kinematics, dynamics, plans and runs.

A tentacle is S segments base to tip, each a 1-DOF soft bending actuator (:mod:`segment`) on
a piecewise-constant-curvature arc. This face re-exports the tentacle body; it defines nothing.

* The description (:class:`Tentacle`, a TOML file): :func:`read_tentacle`, :func:`write_tentacle`,
  :func:`resize`, :func:`with_law` (every segment on one adaptive law), :func:`batch_plants` (B tentacles
  with fabrication variance).
* Kinematics: :func:`segment_frames`, :func:`tip_position`, :func:`tip_jacobian`,
  :func:`backbone_points`, :func:`sample_workspace`; inverse kinematics :func:`solve_ik`,
  :func:`solve_ik_trajectory`.
* Coupled dynamics (a chain of arcs, masses lumped at the tips or spread along the arcs):
  :func:`geometry`, :class:`Geometry`, :func:`coupling_acceleration`, :func:`energy`,
  :func:`tip_positions`, :func:`mass_matrix`, :func:`gravity_moments`, :func:`coupling_force`.
* The coordinator's coupled feedforward (the whole tentacle's inverse dynamics):
  :func:`plan_feedforward`, :func:`plan_channels`, :func:`inverse_dynamics_duty`, :func:`two_channel_setpoints`,
  :func:`valve_duty`, :func:`evaluate_feedforward`; corrected by the telemetry's tracking errors
  through an estimate of the tip payload: :func:`payload_adaptation`, :class:`PayloadAdaptation`,
  :func:`payload_increment`, :class:`PayloadObserver` (the deployed coordinator's),
  :data:`PAYLOAD_GAIN_DEFAULT`.
* Planning at the coordinator's 100 Hz: paths (:func:`figure_eight`, :func:`circle`,
  :func:`waypoints`, :func:`knob_angles`), :func:`plan_tip_path` (its poses balanced by
  :func:`pose_demand`; :func:`rebalance_plan` on another tentacle's), :func:`plan_angles`,
  :func:`plan_path`, and the inverse-dynamic setpoints :func:`plan_setpoints` (eq. 9-10).
* Runs: :func:`tentacle_rollout` (the fast batched simulator, NumPy out),
  :func:`tentacle_closed_loop` (pure JAX, for ``jit``, ``vmap`` and ``grad``), and the main job
  (``tentacle sim``): :func:`plan_tentacle_sim`, :func:`run_tentacle_sim`.
* Comparing the adaptive laws (``tentacle experiment compare``): :func:`compare` (every law x
  scenario x feedforward on held-out tentacles, :data:`HELD_OUT_SEED`), :func:`compare_table`,
  :func:`held_out_plants`, :func:`recovery_time`; the independent actuators' half
  :func:`compare_sine`, :func:`compare_steps`, :func:`step_limit_reason`.
* Tuning the gains by gradient through the coupled closed loop (``tentacle tune``): :func:`tune`,
  :class:`TuneResult`, :func:`tune_problem` (its loss), :data:`TUNED_GAINS`, :func:`minibatches`
  and :func:`take_tentacles` (its steps' minibatches), :func:`part_count` (the parts, one thread
  each, that a step's batch runs in), :func:`held_out_tip_rms` (a description's two-channel plan
  scored on other plants).
* Identifying a tentacle's segments through its coupled model, from one run of it:
  :func:`fit_coupled`, :class:`CoupledFit`, :data:`COUPLED_FIT_FIELDS`, :func:`identify_tentacles`
  (a batch of tentacles run from rest and fitted; :data:`IDENT_S`, :data:`IDENT_ITERATIONS`);
  :func:`checkpointing` and :data:`PLAIN_SCAN_TICKS` (when their gradients are one plain scan).
* Fitting front end: :func:`fit_files`, :func:`write_segment_config`, :func:`read_segment_config`,
  :func:`fitted_description` (a description with the fitted plants).

Wings: :mod:`tentacle.deploy` (segment nodes and the coordinator over zenoh),
:mod:`tentacle.bench`, :mod:`tentacle.viz` (rerun and matplotlib), :mod:`tentacle.cli`.

Examples:
    The tip of the shipped 8-segment tentacle, straight: 0.75 m along its base axis (+z).

    >>> import numpy as np, tentacle
    >>> t = tentacle.read_tentacle()
    >>> [round(float(v), 3) for v in tentacle.tip_position(np.zeros(8), t.lengths_m, t.twists_rad)]
    [0.0, 0.0, 0.75]
"""

from ._chain import STIFFNESS_MARGIN, Geometry, default_stiffness, geometry
from ._closed_loop import PLAIN_SCAN_TICKS, TentacleClosedLoop, checkpointing, tentacle_closed_loop
from ._compare import HELD_OUT_SEED, SCENARIOS, Comparison, compare, compare_table, held_out_plants, recovery_time
from ._compare_actuators import compare_sine, compare_steps, step_limit_reason
from ._coupled_fit import COUPLED_FIT_FIELDS, IDENT_ITERATIONS, IDENT_S, CoupledFit, fit_coupled, identify_tentacles
from ._description import (
    DEFAULT_DESCRIPTION,
    MAX_POPULATION_INDEX,
    MAX_SEGMENTS,
    DescriptionError,
    Tentacle,
    batch_plants,
    read_tentacle,
    resize,
    with_law,
    write_tentacle,
)
from ._distributed_mass import ARC_FRACTIONS, ARC_WEIGHTS
from ._dynamics import (
    COUPLINGS,
    coupling_acceleration,
    coupling_force,
    coupling_terms,
    energy,
    gravity_moments,
    mass_matrix,
    tick_coupling,
    tip_positions,
)
from ._feedforward import (
    FEEDFORWARDS,
    coupling_duty,
    desired_motion,
    evaluate_feedforward,
    feedforward_table,
    gravity_correction,
    inverse_dynamics_duty,
    model_geometry,
    plan_channels,
    plan_feedforward,
    two_channel_setpoints,
    two_channel_tip_rms,
    valve_duty,
)
from ._fit import FitReport, fit_files, fitted_description, read_segment_config, write_segment_config
from ._ik import IKResult, solve_ik, solve_ik_trajectory
from ._kinematics import (
    arc_transform,
    backbone_points,
    sample_workspace,
    segment_frames,
    tip_jacobian,
    tip_position,
)
from ._payload import PAYLOAD_GAIN_DEFAULT, PayloadAdaptation, PayloadObserver, payload_adaptation, payload_increment
from ._plan import (
    BALANCES,
    COORDINATOR_HZ,
    MAX_IK_SEGMENTS,
    RAMP_S,
    TRAJECTORIES,
    Plan,
    PoseDemand,
    backbone_path,
    circle,
    default_balance,
    default_path,
    figure_eight,
    knob_angles,
    plan_angles,
    plan_path,
    plan_setpoints,
    plan_tip_path,
    pose_demand,
    read_angles_csv,
    read_waypoints_csv,
    rebalance_plan,
    resample,
    tip_path,
    waypoints,
)
from ._rollout import TentacleTrace, segment_columns, tentacle_rollout
from ._tentacle_sim import SIM_CONTROLLERS, TentacleSimPlan, TentacleSimResult, plan_tentacle_sim, run_tentacle_sim
from ._tune import TuneResult, held_out_tip_rms, minibatches, take_tentacles, tune
from ._tune_loss import TUNED_GAINS, TuneProblem, part_count, tune_problem

__all__ = [
    "PAYLOAD_GAIN_DEFAULT",
    "PayloadAdaptation",
    "PayloadObserver",
    "payload_adaptation",
    "payload_increment",
    "ARC_FRACTIONS",
    "ARC_WEIGHTS",
    "COORDINATOR_HZ",
    "COUPLINGS",
    "DEFAULT_DESCRIPTION",
    "MAX_IK_SEGMENTS",
    "MAX_POPULATION_INDEX",
    "MAX_SEGMENTS",
    "RAMP_S",
    "SIM_CONTROLLERS",
    "STIFFNESS_MARGIN",
    "TRAJECTORIES",
    "TUNED_GAINS",
    "arc_transform",
    "backbone_path",
    "backbone_points",
    "batch_plants",
    "circle",
    "compare",
    "compare_sine",
    "compare_steps",
    "compare_table",
    "Comparison",
    "coupling_acceleration",
    "coupling_duty",
    "coupling_force",
    "coupling_terms",
    "default_path",
    "default_stiffness",
    "DescriptionError",
    "desired_motion",
    "energy",
    "evaluate_feedforward",
    "FEEDFORWARDS",
    "feedforward_table",
    "figure_eight",
    "fit_files",
    "FitReport",
    "Geometry",
    "geometry",
    "gravity_correction",
    "gravity_moments",
    "HELD_OUT_SEED",
    "held_out_plants",
    "IKResult",
    "inverse_dynamics_duty",
    "knob_angles",
    "mass_matrix",
    "model_geometry",
    "Plan",
    "plan_angles",
    "rebalance_plan",
    "plan_channels",
    "plan_feedforward",
    "plan_path",
    "plan_setpoints",
    "plan_tentacle_sim",
    "plan_tip_path",
    "BALANCES",
    "default_balance",
    "PoseDemand",
    "pose_demand",
    "read_angles_csv",
    "read_segment_config",
    "read_tentacle",
    "read_waypoints_csv",
    "resample",
    "recovery_time",
    "resize",
    "with_law",
    "run_tentacle_sim",
    "sample_workspace",
    "SCENARIOS",
    "segment_columns",
    "segment_frames",
    "solve_ik",
    "solve_ik_trajectory",
    "step_limit_reason",
    "Tentacle",
    "tentacle_closed_loop",
    "tentacle_rollout",
    "TentacleClosedLoop",
    "TuneProblem",
    "TuneResult",
    "TentacleSimPlan",
    "TentacleSimResult",
    "TentacleTrace",
    "tick_coupling",
    "tip_jacobian",
    "tip_path",
    "tune",
    "tune_problem",
    "minibatches",
    "part_count",
    "take_tentacles",
    "held_out_tip_rms",
    "fit_coupled",
    "CoupledFit",
    "COUPLED_FIT_FIELDS",
    "identify_tentacles",
    "IDENT_S",
    "IDENT_ITERATIONS",
    "PLAIN_SCAN_TICKS",
    "checkpointing",
    "tip_position",
    "tip_positions",
    "two_channel_setpoints",
    "two_channel_tip_rms",
    "valve_duty",
    "waypoints",
    "write_segment_config",
    "fitted_description",
    "write_tentacle",
]
