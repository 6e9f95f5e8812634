"""Scripted experts: privileged-state controllers that emit the 7-d OSC actions a policy emits.

``make_expert(env)`` reads the task's BDDL goal and picks the script (:mod:`.expert`);
``rollout_expert`` runs one seeded episode from a settled placement (:mod:`.placement`)
and records what a LIBERO demo needs (:mod:`.episode`).
"""

from t2s.envs.experts.control import NOOP
from t2s.envs.experts.episode import ARM_DIMS, DEFAULT_MAX_STEPS, ExpertEpisode, rollout_expert
from t2s.envs.experts.expert import REVISION, Expert, make_expert
from t2s.envs.experts.placement import sample_placement, settle

__all__ = ["ARM_DIMS", "DEFAULT_MAX_STEPS", "NOOP", "REVISION", "Expert", "ExpertEpisode", "make_expert",
           "rollout_expert", "sample_placement", "settle"]
