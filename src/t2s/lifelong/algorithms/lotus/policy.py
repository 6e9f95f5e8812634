"""LOTUS's hierarchical policy: a library of subgoal-conditioned skill policies and a meta-controller.

As LOTUS's ``BCTransformerSkillPolicy`` and ``MetaCVAETransformerPolicy`` (UT-Austin-RPL/Lotus):

- a **skill policy** is the baseline transformer policy (here the ``nn.Linear`` twin) with the
  instruction token replaced by a subgoal token: the features of the frame ``horizon`` (30)
  steps ahead within the skill's segment (LOTUS: the agentview image there, through the
  skill's own encoder). It is the twin with ``language_dim`` = the subgoal's size, fed the
  subgoal where the twin takes the instruction embedding;
- the **meta-controller** reads the newest agentview features and the instruction, and
  predicts which skill acts (a classifier over ``MAX_SKILLS`` outputs masked to the skills
  found so far) and the subgoal it acts towards (a conditional VAE: an encoder of (state,
  subgoal) to a Gaussian latent, a decoder of (state, latent) to the subgoal; loss
  cross-entropy + squared error + ``kl_weight`` · KL, LOTUS's 0.01 · 400 = 4);
- **acting**: every ``meta_every`` (5) steps the meta-controller picks the likeliest skill
  and decodes a subgoal from a latent drawn from N(0, I) (the episode's own stream); when
  the skill changes its policy starts a fresh history, as LOTUS resets it.

Deviations (frozen features instead of images): the subgoal is the frozen features of both
cameras there, each L2-normalised (LOTUS: a 64-d embedding of the agentview image by the
skill's trained encoder, which the meta-controller regresses); the meta-controller sees the
current step only through an MLP (LOTUS: a 10-step transformer over agentview images with
FiLM on the task embedding).
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from t2s import T2SError
from t2s.models.policy import History, LinearPolicy, PolicyConfig, eval_mode, proprio_statistics

#: The meta-controller's skill outputs (LOTUS's fixed 20, masked to the skills found).
MAX_SKILLS = 20


def subgoal_features(agentview: Tensor | np.ndarray, eye_in_hand: Tensor | np.ndarray) -> Tensor:
    """A frame's subgoal: both cameras' features, each L2-normalised, side by side (..., 2F)."""
    views = [F.normalize(torch.as_tensor(np.asarray(v, dtype=np.float32)), dim=-1) for v in (agentview, eye_in_hand)]
    return torch.cat(views, dim=-1)


class MetaController(nn.Module):
    """Which skill acts and towards which subgoal, from the newest agentview features and the instruction."""

    def __init__(self, visual_dim: int, language_dim: int, subgoal_dim: int, width: int = 256,
                 latent: int = 64, kl_weight: float = 4.0) -> None:
        super().__init__()
        self.latent, self.kl_weight = latent, kl_weight
        self.state = nn.Sequential(nn.Linear(visual_dim + language_dim, width), nn.GELU(), nn.Linear(width, width))
        self.skill = nn.Sequential(nn.Linear(width, 300), nn.LeakyReLU(), nn.Linear(300, 400), nn.LeakyReLU(),
                                   nn.Linear(400, MAX_SKILLS))
        self.encoder = nn.Sequential(nn.Linear(width + subgoal_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
                                     nn.Linear(256, 2 * latent))
        self.decoder = nn.Sequential(nn.Linear(width + latent, 300), nn.ReLU(), nn.Linear(300, 400), nn.ReLU(),
                                     nn.Linear(400, subgoal_dim))

    def _state(self, agentview: Tensor, language: Tensor) -> Tensor:
        return self.state(torch.cat([F.normalize(agentview, dim=-1), language], dim=-1))

    def _logits(self, state: Tensor, num_skills: int) -> Tensor:
        logits = self.skill(state)
        return logits.masked_fill(torch.arange(MAX_SKILLS, device=logits.device) >= num_skills, float("-inf"))

    def loss(self, agentview: Tensor, language: Tensor, skills: Tensor, subgoals: Tensor, num_skills: int) -> Tensor:
        """Cross-entropy of the skill + the CVAE's reconstruction and weighted KL, per step, mean."""
        state = self._state(agentview, language)
        ce = F.cross_entropy(self._logits(state, num_skills), skills)
        mu, logvar = self.encoder(torch.cat([state, subgoals], dim=-1)).chunk(2, dim=-1)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        recon = (self.decoder(torch.cat([state, z], dim=-1)) - subgoals).pow(2).sum(-1).mean()
        kl = -0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1).mean()
        return ce + recon + self.kl_weight * kl

    @torch.no_grad()
    def decide(self, agentview: Tensor, language: Tensor, num_skills: int,
               generators: Sequence[torch.Generator | None]) -> tuple[Tensor, Tensor]:
        """The likeliest skill per row and a subgoal decoded from a latent drawn from N(0, I)."""
        state = self._state(agentview, language)
        z = torch.stack([torch.randn(self.latent, generator=g) for g in generators])
        return self._logits(state, num_skills).argmax(-1), self.decoder(torch.cat([state, z], dim=-1))


class SkillHistory:
    """One rollout under the hierarchical policy: the instruction, the acting skill and its
    own history (whose "language" is the current subgoal)."""

    def __init__(self, language: Tensor, generator: torch.Generator | None) -> None:
        self.language, self.generator = language, generator
        self.step = -1
        self.newest: dict[str, Tensor | np.ndarray] = {}
        self.skill: int | None = None
        self.inner: History | None = None
        self.steps: list = []  # act_batch's emptiness check: the newest step, once pushed

    def push(self, proprio: Tensor | np.ndarray, agentview: Tensor | np.ndarray,
             eye_in_hand: Tensor | np.ndarray) -> None:
        self.newest = {"proprio": proprio, "agentview": agentview, "eye_in_hand": eye_in_hand}
        self.steps = [self.newest]
        self.step += 1
        if self.inner is not None:
            self.inner.push(proprio, agentview, eye_in_hand)

    def acting(self) -> tuple[int, History]:
        """The skill acting in this rollout and its own history, chosen at the first step
        (``act_batch`` decides on every rollout's first step)."""
        if self.skill is None or self.inner is None:
            raise RuntimeError("no skill chosen yet: HierarchicalPolicy.act_batch chooses one at the first step")
        return self.skill, self.inner


class HierarchicalPolicy(nn.Module):
    """LOTUS's skills and meta-controller (module docstring). ``trained_skills``: the ones
    the current stage may change (LOTUS trains only the skills the new task's segments use)."""

    unread = LinearPolicy.unread  # its skills are twins: no token pool
    proprio_mean: Tensor
    proprio_std: Tensor

    def __init__(self, config: PolicyConfig, horizon: int = 30, meta_every: int = 5, seed: int = 0) -> None:
        super().__init__()
        self.config, self.horizon, self.meta_every, self.seed = config, horizon, meta_every, seed
        self.subgoal_dim = 2 * config.visual_dim
        self.skills = nn.ModuleList()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.meta = MetaController(config.visual_dim, config.language_dim, self.subgoal_dim)
        self.register_buffer("proprio_mean", torch.zeros(config.proprio_dim))
        self.register_buffer("proprio_std", torch.ones(config.proprio_dim))
        self.trained_skills: set[int] = set()
        # per task: each frame's skill and subgoal row (set by the algorithm from its skill library)
        self.frame_skills: dict[int, np.ndarray] = {}
        self.frame_subgoals: dict[int, Tensor] = {}

    def grow(self, num_skills: int) -> None:
        """Add fresh skill policies up to ``num_skills`` (each seeded by its index)."""
        if num_skills > MAX_SKILLS:
            raise T2SError(f"LOTUS found {num_skills} skills; its meta-controller has {MAX_SKILLS} outputs")
        while len(self.skills) < num_skills:  # the twin with the subgoal in the instruction's place
            config = replace(self.config, language_dim=self.subgoal_dim, seed=self.seed + 1 + len(self.skills))
            self.skills.append(LinearPolicy(config))
            self._share_statistics(self.skills[-1])

    def fit_proprio_normalisation(self, proprio: np.ndarray | Tensor) -> None:
        """The policies' statistics (``Policy.fit_proprio_normalisation``), shared by every skill."""
        mean, std = proprio_statistics(proprio)
        with torch.no_grad():
            self.proprio_mean.copy_(mean)
            self.proprio_std.copy_(std)
        for skill in self.skills:
            self._share_statistics(skill)

    def _share_statistics(self, skill: nn.Module) -> None:
        assert isinstance(skill, LinearPolicy)  # what grow adds
        with torch.no_grad():
            skill.proprio_mean.copy_(self.proprio_mean)
            skill.proprio_std.copy_(self.proprio_std)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [*self.meta.parameters(), *(p for s in sorted(self.trained_skills) for p in self.skills[s].parameters())]

    # ------------------------------------------------------------------ training

    def loss(self, batch: Mapping[str, Tensor], task: int) -> Tensor:
        """Each window's skill policy on its subgoal (windows of skills not in training skipped)
        plus the meta-controller's loss on every window; a mean over the batch's windows."""
        task_ids, steps = batch["task"].numpy(), batch["step"].numpy()
        skills = torch.empty(len(steps), dtype=torch.long)
        subgoals = torch.empty(len(steps), self.subgoal_dim)
        for t in np.unique(task_ids):  # a batch holds one task's windows, or a few with replay
            rows = task_ids == t
            skills[rows] = torch.from_numpy(self.frame_skills[int(t)][steps[rows]])
            subgoals[rows] = self.frame_subgoals[int(t)][steps[rows]].float()
        total = torch.zeros(())
        for s in torch.unique(skills).tolist():
            if s not in self.trained_skills:
                continue
            rows = torch.nonzero(skills == s).squeeze(1)
            part = {k: v[rows] for k, v in batch.items() if k not in ("language",)}
            part["language"] = subgoals[rows]
            total = total + self._skill(s).loss(part, 0) * len(rows) / len(skills)
        newest = batch["agentview"][:, 0]  # window step 0: the window's own frame (history 1 in the laptop profile)
        return total + self.meta.loss(newest, batch["language"], skills, subgoals, len(self.skills))

    # ------------------------------------------------------------------ acting

    def samples(self, greedy: bool) -> bool:
        """Always: the meta-controller decodes each subgoal from a latent drawn from N(0, I)."""
        return True

    def new_history(self, language: Tensor | np.ndarray, sampling_seed: int | None = None) -> SkillHistory:
        generator = None if sampling_seed is None else torch.Generator().manual_seed(sampling_seed)
        return SkillHistory(torch.as_tensor(language, dtype=torch.float32), generator)

    @contextlib.contextmanager
    def acting(self, task: int) -> Iterator[None]:
        with eval_mode(self), torch.inference_mode():
            yield

    @torch.no_grad()
    def act_batch(self, histories: Sequence[SkillHistory], task: int, greedy: bool = False) -> Tensor:
        """The meta-controller re-decides every ``meta_every`` steps; each skill acts for its rollouts."""
        due = [h for h in histories if h.skill is None or h.step % self.meta_every == 0]
        if due:
            agentview = torch.stack([torch.as_tensor(h.newest["agentview"], dtype=torch.float32) for h in due])
            language = torch.stack([h.language for h in due])
            skills, subgoals = self.meta.decide(agentview, language, len(self.skills), [h.generator for h in due])
            for h, skill, subgoal in zip(due, skills.tolist(), subgoals):
                if skill != h.skill:  # a new skill starts from a fresh history, as LOTUS resets it
                    h.skill = skill
                    h.inner = self._skill(skill).new_history(subgoal)
                    h.inner.generator = h.generator
                    h.inner.push(**h.newest)
                h.acting()[1].language = subgoal
        actions = torch.zeros(len(histories), self.config.action_dim)
        acting = [h.acting() for h in histories]
        for skill in sorted({s for s, _ in acting}):
            rows = [i for i, (s, _) in enumerate(acting) if s == skill]
            actions[rows] = self._skill(skill).act_batch([acting[i][1] for i in rows], 0, greedy)
        return actions

    def _skill(self, k: int) -> LinearPolicy:
        skill = self.skills[k]
        assert isinstance(skill, LinearPolicy)  # what grow adds
        return skill

    def fingerprint(self, task: int) -> str:
        """A hash of every skill and the meta-controller: all of it can act for any task."""
        digest = hashlib.sha256(f"skills:{len(self.skills)}".encode())
        for name, value in self.state_dict().items():  # tensors, and each skill's config (its extra state)
            digest.update(name.encode())
            data = value.cpu().contiguous().numpy().tobytes() if isinstance(value, Tensor) else repr(value).encode()
            digest.update(data)
        return digest.hexdigest()
