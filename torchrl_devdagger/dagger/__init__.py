"""The DAgger loop: expert-query transform, gates, aggregated dataset, novice learners, trainer."""
from torchrl_devdagger.dagger.checkpoint import CheckpointError, can_snapshot, load_checkpoint, save_checkpoint
from torchrl_devdagger.dagger.budget import LabelBudgetGate, split_budget
from torchrl_devdagger.dagger.paced import PacedGate
from torchrl_devdagger.dagger.fleet import FleetGate
from torchrl_devdagger.dagger.decision_gate import DecisionGate, log_std_over_margin, wrong_action_probability
from torchrl_devdagger.dagger.oracle_gate import EXPERT_LABEL_KEY, OracleGate, mistake_costs
from torchrl_devdagger.dagger.collectors import (
    BACKENDS,
    load_worker_query_states,
    make_collector,
    sync_policy,
    worker_query_states,
)
from torchrl_devdagger.dagger.requirements import check_gate_inputs, ensure_step_counter, gate_input_keys, has_step_count
from torchrl_devdagger.dagger.dataset import LABEL_MODES, WHEN_FULL, LabelledReplayBuffer, LowestStdWriter
from torchrl_devdagger.dagger.gate_registry import GATES, make_gate
from torchrl_devdagger.dagger.gates import (
    AlwaysQuery,
    BetaMixtureGate,
    Gate,
    GateDecision,
    NeverQuery,
    QuantileGate,
    RandomGate,
    UncertaintyGate,
    WarmupGate,
)
from torchrl_devdagger.dagger.learners import TRAIN_FEATURE_SCHEDULES, GPLearner, NoviceLearner, flip_width, negate
from torchrl_devdagger.dagger.nn_learners import ActionFromLoc, EnsembleLearner, MLPLearner
from torchrl_devdagger.dagger.query_transform import ExpertQueryTransform
from torchrl_devdagger.dagger.state_estimate import FrameStore, StateEstimateLearner
from torchrl_devdagger.dagger.resume import EnvSnapshot, find_transform
from torchrl_devdagger.dagger.stats import TrainResult, time_ordered
from torchrl_devdagger.dagger.trainer import DAggerTrainer, RunCheckpoint

__all__ = [
    "ActionFromLoc",
    "AlwaysQuery",
    "BACKENDS",
    "BetaMixtureGate",
    "CheckpointError",
    "can_snapshot",
    "check_gate_inputs",
    "ensure_step_counter",
    "gate_input_keys",
    "has_step_count",
    "DAggerTrainer",
    "EnsembleLearner",
    "ExpertQueryTransform",
    "FrameStore",
    "StateEstimateLearner",
    "FleetGate",
    "PacedGate",
    "GATES",
    "WHEN_FULL",
    "make_collector",
    "sync_policy",
    "LabelBudgetGate",
    "DecisionGate",
    "EXPERT_LABEL_KEY",
    "OracleGate",
    "mistake_costs",
    "wrong_action_probability",
    "log_std_over_margin",
    "split_budget",
    "load_worker_query_states",
    "worker_query_states",
    "GPLearner",
    "Gate",
    "GateDecision",
    "LABEL_MODES",
    "LabelledReplayBuffer",
    "LowestStdWriter",
    "MLPLearner",
    "NeverQuery",
    "NoviceLearner",
    "QuantileGate",
    "RandomGate",
    "TRAIN_FEATURE_SCHEDULES",
    "TrainResult",
    "UncertaintyGate",
    "WarmupGate",
    "find_transform",
    "EnvSnapshot",
    "RunCheckpoint",
    "time_ordered",
    "flip_width",
    "load_checkpoint",
    "make_gate",
    "negate",
    "save_checkpoint",
]
