"""The T2S policy and its nn.Linear twin: no forgetting, tokens only, checkpoints, causality, acting."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

from t2s import T2SError
from t2s.lifelong.config import RunConfig, profile
from t2s.models import History, LinearPolicy, PolicyConfig, T2SPolicy, pattention_layers
from t2s.models.policy import Policy, make_policy
from t2s.models.transformer import MLP, Linear

EMBED = 384


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny models run fastest on one thread, and the machine is shared."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def config(**overrides: object) -> PolicyConfig:
    return PolicyConfig.profile("test", **overrides)


def instructions(num_tasks: int, seed: int, spread: float = 0.3) -> list[Tensor]:
    """Correlated unit-norm instruction embeddings (a common base plus noise): tasks share tokens."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(EMBED, generator=g)
    return [F.normalize(base + spread * torch.randn(EMBED, generator=g), dim=0) for _ in range(num_tasks)]


def train(policy: Policy, task: int, params: list[torch.nn.Parameter], steps: int = 5, lr: float = 1e-2) -> list[float]:
    """Steps of the real optimizer (AdamW with weight decay) on a task's own batch; the losses."""
    batch = policy.dummy_batch(4, policy.config.history, seed=100 + task)
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=0.1)
    losses = []
    for _ in range(steps):
        optimizer.zero_grad()
        loss = policy.loss(batch, task)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return losses


@torch.no_grad()
def outputs(policy: Policy, batch: dict[str, Tensor], task: int) -> dict[str, Tensor]:
    policy.eval()
    out = policy(batch, task)
    policy.train()
    return out


# ------------------------------------------------------------------ the invariant

VARIANTS = [
    dict(head="gmm", normalisation="softmax"),
    dict(head="mse", normalisation="l2_gelu"),
    dict(head="mse", normalisation="softmax", chunk=3, dropout=0.1),
    dict(head="gmm", visual="map", chunk=3, normalisation="l2_gelu", dropout=0.1),
]


@pytest.mark.parametrize("optimizer_over", ["task tokens", "all parameters"])
@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: "-".join(f"{k}={v[k]}" for k in v))
def test_training_a_new_task_leaves_earlier_tasks_bit_identical(variant, optimizer_over):
    policy = T2SPolicy(config(**variant), num_tasks=3)
    probe = policy.dummy_batch(3, policy.config.history, seed=7)
    for task, embedding in enumerate(instructions(3, seed=1)):
        policy.add_task(task, embedding)
        before = [outputs(policy, probe, t) for t in range(task + 1)]
        fingerprints = [policy.fingerprint(t) for t in range(task + 1)]
        params = policy.trainable_parameters()
        if optimizer_over == "all parameters":  # the AdamW trap (decay moves zero-grad parameters) at its worst
            policy.requires_grad_(True)
            params = list(policy.parameters())
        train(policy, task, params)
        after = [outputs(policy, probe, t) for t in range(task + 1)]
        for old in range(task):
            for key in before[old]:
                assert torch.equal(before[old][key], after[old][key]), f"task {task} changed task {old}'s {key}"
        assert all(not torch.equal(before[task][k], after[task][k]) for k in before[task]), "task did not train"
        # What the runner relies on to copy an evaluation: unchanged tasks keep their fingerprint.
        assert [policy.fingerprint(t) for t in range(task)] == fingerprints[:task]
        assert policy.fingerprint(task) != fingerprints[task]
    shared = [row.shared for layers in policy.token_report().values() for row in layers.values()]
    assert sum(shared) > 0, "no token was shared: detached shared tokens went untested"


def test_the_twins_fingerprint_follows_every_weight_and_the_input_statistics():
    twin, copy = LinearPolicy(config(head="mse")), LinearPolicy(config(head="mse"))
    assert twin.fingerprint(0) == copy.fingerprint(0) == twin.fingerprint(1)  # one network for all tasks
    train(twin, 0, list(twin.parameters()), steps=1)
    assert twin.fingerprint(0) != copy.fingerprint(0)
    copy.load_state_dict(twin.state_dict())
    assert twin.fingerprint(0) == copy.fingerprint(0)
    copy.fit_proprio_normalisation(torch.randn(50, copy.config.proprio_dim))
    assert twin.fingerprint(0) != copy.fingerprint(0)


def test_every_parameter_is_a_pool_token():
    policy = T2SPolicy(config(visual="map"), num_tasks=2)
    for task, embedding in enumerate(instructions(2, seed=2)):
        policy.add_task(task, embedding)
    layers = pattention_layers(policy).values()
    pool = {id(p) for layer in layers for blocks in (layer.key_blocks, layer.value_blocks) for p in blocks}
    assert {id(p) for p in policy.parameters()} == pool
    statistics = {id(policy.proprio_mean), id(policy.proprio_std)}  # fixed input standardisation
    assert {id(b) for b in policy.buffers()} == {id(b) for layer in layers for b in layer.buffers()} | statistics
    assert len(layers) == 4 + 5 * policy.config.n_layers + 1  # inputs, q/k/v/out/ffn per block, head
    expected = {id(layer.key_blocks[1]) for layer in layers} | {id(layer.value_blocks[1]) for layer in layers}
    assert {id(p) for p in policy.trainable_parameters()} == expected
    assert {id(p) for p in policy.parameters() if p.requires_grad} == expected


# ------------------------------------------------------------- selections

@pytest.mark.parametrize("mu", [0.0, 0.25, 0.5, 1.0])
def test_mu_cap_shared_and_specific_counts_and_the_report_agree_with_the_selections(mu):
    num_tasks = 4
    c = config(mu=mu, attn_tokens=8, ffn_tokens=12)
    policy = T2SPolicy(c, num_tasks=num_tasks)
    order = [2, 0, 3, 1]
    embeddings = instructions(num_tasks, seed=3, spread=0.2)
    for task in order:
        policy.add_task(task, embeddings[task])
    report = policy.token_report()
    assert list(report) == order
    capped, layers = 0, pattention_layers(policy)
    for name, layer in layers.items():
        j, cap = layer.config.tokens_per_task, math.floor(mu * layer.config.tokens_per_task + 1e-9)
        kind = ("ffn" if name.endswith("ffn") else "head" if name == "head_map"
                else "attn" if "attn" in name else "input")
        assert j == {"ffn": c.ffn_tokens, "head": c.head_tokens, "attn": c.attn_tokens, "input": c.input_tokens}[kind]
        seen = torch.zeros(layer.config.n_tokens, dtype=torch.bool)
        for task in order:
            selected, row = layer.selection[task], report[task][name]
            shared = int((selected & seen).sum())
            assert int(selected.sum()) == j and shared <= cap
            assert torch.equal(layer.owner == task, selected & ~seen), "specific tokens must be fresh"
            assert (row.shared, row.specific) == (shared, j - shared) == (shared, layer.key_blocks[task].shape[0])
            assert row.trainable_fraction == row.specific / j
            capped += shared == cap and 0 < cap < j
            seen |= selected
        assert torch.equal(seen, layer.global_mask)
    if 0 < mu < 1:
        assert capped > 0, "the cap never bound; the property was not exercised"
    current = order[-1]
    width = sum(report[current][n].specific * (layer.config.d_in + layer.config.d_out) for n, layer in layers.items())
    assert sum(p.numel() for p in policy.trainable_parameters()) == width


# ------------------------------------------------------------- checkpoints

def test_save_and_load_restore_outputs_and_selections_exactly(tmp_path):
    policy = T2SPolicy(config(visual="map", chunk=2), num_tasks=3)
    embeddings = instructions(3, seed=4)
    for task in (2, 0):
        policy.add_task(task, embeddings[task])
        train(policy, task, policy.trainable_parameters(), steps=3)
    path = policy.save(tmp_path / "policy.pt")
    assert list(tmp_path.iterdir()) == [path], "the atomic write left a temporary file"
    torch.manual_seed(123)  # a loaded policy must not depend on the random state
    loaded = T2SPolicy.load(path)
    assert loaded.config == policy.config and loaded.num_tasks == 3
    probe = policy.dummy_batch(2, policy.config.history, seed=9)
    for task in (2, 0):
        mine, theirs = outputs(policy, probe, task), outputs(loaded, probe, task)
        assert all(torch.equal(mine[k], theirs[k]) for k in mine)
    for name, layer in pattention_layers(policy).items():
        twin = pattention_layers(loaded)[name]
        for buffer in ("selection", "owner", "order"):
            assert torch.equal(getattr(layer, buffer), getattr(twin, buffer))
    assert loaded.token_report() == policy.token_report()
    assert [p.shape for p in loaded.trainable_parameters()] == [p.shape for p in policy.trainable_parameters()]
    for twin in (policy, loaded):  # training goes on identically
        twin.add_task(1, embeddings[1])
        train(twin, 1, twin.trainable_parameters(), steps=2)
    assert torch.equal(outputs(policy, probe, 1)["means"], outputs(loaded, probe, 1)["means"])


def test_a_checkpoint_from_before_the_std_floor_existed_loads_with_the_floor_it_was_trained_with(tmp_path):
    """Older versions had no ``min_std`` field and used LIBERO's 1e-4: an old checkpoint and
    an old run's stored config read as that, not as today's default."""
    policy = LinearPolicy(config(head="gmm", min_std=1e-4))
    path = policy.save(tmp_path / "policy.pt")
    state = torch.load(path, weights_only=False)
    del state["state_dict"]["_extra_state"]["config"]["min_std"]
    torch.save(state, path)
    loaded = LinearPolicy.load(path)
    assert loaded.config.min_std == 1e-4 and loaded.head.min_std == 1e-4
    with pytest.raises(T2SError, match="min_std"):  # and it does not fit today's default
        LinearPolicy(config(head="gmm")).restore(path)
    stored = profile("smoke").to_dict()
    del stored["policy"]["min_std"]
    assert RunConfig.from_dict(stored).policy.min_std == 1e-4


def test_a_run_and_checkpoint_from_before_proprio_read_as_libero_s_joints_and_a_width_that_does_not_fit_is_refused(
        tmp_path):
    """Older versions stored ``proprio_dim`` (9: joints and gripper) where ``proprio`` now sets it."""
    stored = profile("smoke").to_dict()
    del stored["policy"]["proprio"]
    stored["policy"]["proprio_dim"] = 9
    old = RunConfig.from_dict(stored)
    assert old.policy.proprio == "joints" and old.policy.proprio_dim == 9 and profile("smoke").differences(old) == []
    policy = LinearPolicy(config())
    path = policy.save(tmp_path / "policy.pt")
    state = torch.load(path, weights_only=False)
    extra = state["state_dict"]["_extra_state"]["config"]
    del extra["proprio"]
    extra["proprio_dim"] = 9
    torch.save(state, path)
    assert LinearPolicy.load(path).config.proprio == "joints"
    stored["policy"]["proprio_dim"] = 12
    with pytest.raises(T2SError, match="proprio_dim=12"):
        RunConfig.from_dict(stored)
    wider = T2SPolicy(config(proprio="joints+ee_pos"), num_tasks=1)
    wider.add_task(0, instructions(1, seed=5)[0])
    batch = wider.dummy_batch(2, wider.config.history, seed=1)
    assert batch["proprio"].shape[-1] == 12 and outputs(wider, batch, 0)["means"].shape[0] == 2


def test_a_t2s_run_from_before_key_std_existed_reads_as_tokenformers_keys_and_resumes(tmp_path):
    """Older versions drew l2_gelu keys at Tokenformer's 0.02: an old run's config reads as
    that (so a sweep does not take it for today's recipe), and its checkpoint, whose keys
    are trained values, loads into today's policy and acts exactly as saved."""
    stored = profile("smoke").to_dict()
    del stored["policy"]["key_std"]
    old = RunConfig.from_dict(stored)
    assert old.policy.key_std == 0.02
    assert profile("smoke").differences(old, unread=T2SPolicy.unread) == ["policy.key_std: 0.1 → 0.02"]
    assert profile("smoke").differences(old, unread=LinearPolicy.unread) == []
    policy = T2SPolicy(config(key_std=0.02), num_tasks=2)
    policy.add_task(0, instructions(1, seed=5)[0])
    path = policy.save(tmp_path / "policy.pt")
    state = torch.load(path, weights_only=False)
    for key, extra in state["state_dict"].items():  # the policy's and every layer's stored config
        if key.endswith("_extra_state"):
            del extra["config"]["key_std"]
    torch.save(state, path)
    today = T2SPolicy(config(), num_tasks=2)
    today.restore(path)
    probe = policy.dummy_batch(3, policy.config.history, seed=1)
    assert torch.equal(outputs(policy, probe, 0)["means"], outputs(today, probe, 0)["means"])


@pytest.mark.parametrize(
    "change", [{"chunk": 3}, {"history": 3}, {"head": "mse"}, {"d_model": 8}, {"mu": 0.25}, {"visual": "pooled"}]
)
def test_loading_into_another_configuration_is_a_clear_error(tmp_path, change):
    base = config(visual="map", chunk=2)
    policy = T2SPolicy(base, num_tasks=2)
    policy.add_task(0, instructions(1, seed=5)[0])
    path = policy.save(tmp_path / "policy.pt")
    other = T2SPolicy(dataclasses.replace(base, **change), num_tasks=2)
    (field,) = change
    with pytest.raises(T2SError, match=field):
        other.restore(path)


def test_loading_the_wrong_kind_or_task_count_is_a_clear_error_and_seed_is_init_only(tmp_path):
    policy = T2SPolicy(config(), num_tasks=2)
    policy.add_task(0, instructions(1, seed=6)[0])
    path = policy.save(tmp_path / "policy.pt")
    with pytest.raises(T2SError, match="num_tasks"):
        T2SPolicy(config(), num_tasks=3).restore(path)
    with pytest.raises(T2SError, match="T2SPolicy"):
        LinearPolicy.load(path)
    other_seed = T2SPolicy(config(seed=5), num_tasks=2)
    other_seed.restore(path)
    probe = policy.dummy_batch(2, 3)
    assert torch.equal(outputs(policy, probe, 0)["means"], outputs(other_seed, probe, 0)["means"])
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(T2SError, match="cannot read"):
        T2SPolicy.load(tmp_path / "junk.pt")
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(T2SError, match="not a t2s policy"):
        T2SPolicy.load(tmp_path / "foreign.pt")


def test_the_linear_twin_saves_and_loads(tmp_path):
    twin = LinearPolicy(config(head="mse"))
    train(twin, 0, twin.trainable_parameters(), steps=2)
    loaded = LinearPolicy.load(twin.save(tmp_path / "twin.pt"))
    probe = twin.dummy_batch(2, 4)
    assert torch.equal(outputs(twin, probe, 0)["actions"], outputs(loaded, probe, 0)["actions"])


def test_policy_load_builds_the_kind_the_file_holds(tmp_path):
    for architecture, kind in (("t2s", T2SPolicy), ("linear", LinearPolicy)):
        saved = make_policy(architecture, config(), num_tasks=1)
        loaded = Policy.load(saved.save(tmp_path / f"{architecture}.pt"))
        assert type(loaded) is kind and loaded.config == saved.config
    with pytest.raises(T2SError, match="unknown policy architecture 'mlp'"):
        make_policy("mlp", config(), num_tasks=1)


# ------------------------------------------------------------------ causality

@pytest.mark.parametrize("kind", ["t2s", "linear"])
@pytest.mark.parametrize("visual", ["pooled", "map"])
def test_a_step_never_sees_later_steps(kind, visual):
    c = config(visual=visual)
    policy = T2SPolicy(c, num_tasks=1) if kind == "t2s" else LinearPolicy(c)
    if kind == "t2s":
        policy.add_task(0, instructions(1, seed=7)[0])
    batch = policy.dummy_batch(2, c.history, seed=1)
    base = outputs(policy, batch, 0)
    for t in range(1, c.history):
        changed = {k: v.clone() for k, v in batch.items()}
        for key in ("proprio", "agentview", "eye_in_hand"):
            changed[key][:, t] += torch.randn_like(changed[key][:, t])
        out = outputs(policy, changed, 0)
        for key in base:
            assert torch.equal(out[key][:, :t], base[key][:, :t]), f"step {t} leaked into earlier {key}"
            assert not torch.equal(out[key][:, t], base[key][:, t])


# ------------------------------------------------------------------ the twin

@pytest.mark.parametrize("profile", ["libero", "laptop"])
def test_the_linear_twin_has_the_same_architecture_and_about_the_active_parameters(profile):
    c = PolicyConfig.profile(profile)
    policy, twin = T2SPolicy(c, num_tasks=1), LinearPolicy(c, num_tasks=10)
    policy.add_task(0, instructions(1, seed=8)[0])
    maps = {name for name, m in twin.named_modules() if isinstance(m, (Linear, MLP))}
    assert maps == set(pattention_layers(policy))
    batch = policy.dummy_batch(2, c.history)
    mine, theirs = outputs(policy, batch, 0), outputs(twin, batch, 0)
    assert {k: v.shape for k, v in mine.items()} == {k: v.shape for k, v in theirs.items()}
    active = sum(p.numel() for p in policy.trainable_parameters())  # one task, all its tokens fresh
    ratio = sum(p.numel() for p in twin.parameters()) / active
    assert 0.75 < ratio < 1.25, f"twin has {ratio:.2f}× the active parameters of one T2S task"
    assert {id(p) for p in twin.trainable_parameters()} == {id(p) for p in twin.parameters()}


# ------------------------------------------------------------------ learning

@pytest.mark.parametrize("kind", ["t2s", "linear"])
@pytest.mark.parametrize("head", ["gmm", "mse"])
def test_the_loss_falls_when_overfitting_one_batch(kind, head):
    c = config(head=head)
    policy = T2SPolicy(c, num_tasks=2) if kind == "t2s" else LinearPolicy(c)
    if kind == "t2s":
        policy.add_task(0, instructions(1, seed=9)[0])
    losses = train(policy, 0, policy.trainable_parameters(), steps=50)
    first, last = sum(losses[:3]) / 3, sum(losses[-3:]) / 3
    if head == "gmm":  # a negative log-likelihood: no natural zero
        assert last < first - 1.0, losses
    else:
        assert last < 0.75 * first, losses


def overfit(policy: Policy, batch: dict[str, Tensor], params: list[torch.nn.Parameter], steps: int, lr: float) -> None:
    """Plain AdamW steps on one fixed batch of task 0."""
    optimizer = torch.optim.AdamW(params, lr=lr)
    for _ in range(steps):
        loss = policy.loss(batch, 0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


@pytest.mark.parametrize("normalisation", ["softmax", "l2_gelu"])
def test_either_theta_fits_a_fixed_batch_far_below_the_mean_predictor(normalisation):
    """The laptop-sized T2S policy memorises 64 random windows with either Θ (to an order of
    magnitude below the mean predictor). A plain softmax of the raw scores (near-uniform
    attention: every map the mean of its values) stayed at the mean predictor's loss here."""
    torch.manual_seed(0)
    policy = T2SPolicy(PolicyConfig.profile("laptop", normalisation=normalisation, dropout=0.0), num_tasks=2)
    policy.add_task(0, instructions(1, seed=9)[0])
    batch = policy.dummy_batch(64, 1, seed=1)
    mean_predictor = float(((batch["actions"] - batch["actions"].mean(0)) ** 2).mean())
    overfit(policy, batch, policy.trainable_parameters(), steps=300, lr=1e-3)
    assert float(policy.loss(batch, 0).detach()) < 0.1 * mean_predictor


def test_the_gmm_head_fits_varying_dimensions_beside_constant_ones_above_its_std_floor():
    """The experts hold the rotation still: constant action dimensions. The std floor keeps
    their likelihood bounded, so the head still fits the dimensions that vary."""
    torch.manual_seed(0)
    policy = LinearPolicy(config(head="gmm", dropout=0.0, chunk=2))
    batch = policy.dummy_batch(32, 1, seed=3)
    batch["actions"][..., 3:6] = 0.0
    overfit(policy, batch, list(policy.parameters()), steps=400, lr=3e-3)
    with torch.no_grad():
        out = policy(batch, 0)
        predicted = policy.head.predict(out, greedy=True)
    assert float(out["stds"].min()) >= policy.config.min_std
    varying = [0, 1, 2, 6]
    error = float(((predicted - batch["actions"])[..., varying] ** 2).mean())
    assert error < 0.3 * float(batch["actions"][..., varying].var())  # the mean predictor: 1 × the variance


def test_the_mask_leaves_padded_targets_out_of_the_loss():
    policy = LinearPolicy(config(chunk=2, head="mse"))
    batch = policy.dummy_batch(2, 3)
    mask = torch.ones(2, 3, 2, dtype=torch.bool)
    mask[0, 2], mask[1, 1, 1] = False, False  # a padded step, and a chunk target past a demo's end
    garbage = batch["actions"].clone()
    garbage[~mask] = 100.0
    assert torch.equal(policy.loss({**batch, "mask": mask}, 0),
                       policy.loss({**batch, "mask": mask, "actions": garbage}, 0))
    assert not torch.allclose(policy.loss(batch, 0), policy.loss({**batch, "actions": garbage}, 0))
    steps = torch.ones(2, 3, dtype=torch.bool)
    steps[0, 2] = False  # (B, T): whole steps
    garbage = batch["actions"].clone()
    garbage[0, 2] = 100.0
    assert torch.equal(policy.loss({**batch, "mask": steps}, 0),
                       policy.loss({**batch, "mask": steps[..., None].expand(2, 3, 2), "actions": garbage}, 0))


# ------------------------------------------------------------------ acting

def rollout(policy: Policy, task: int, steps: int, greedy: bool) -> tuple[History, list[dict], list[Tensor]]:
    """Push random observations one by one and act on each; the history, observations, actions."""
    g = torch.Generator().manual_seed(11)
    history = policy.new_history(instructions(1, seed=10)[0])
    observations, actions = [], []
    for _ in range(steps):
        view = policy.config.view_shape()
        obs = {"proprio": torch.randn(9, generator=g), "agentview": torch.randn(view, generator=g),
               "eye_in_hand": torch.randn(view, generator=g)}
        history.push(**obs)
        observations.append(obs)
        actions.append(policy.act(history, task, greedy=greedy))
    return history, observations, actions


@pytest.mark.parametrize("architecture", ["t2s", "linear"])
def test_acting_gives_the_actions_of_plain_calls_and_then_lets_training_go_on(architecture):
    """``Policy.acting`` (what evaluation runs in) changes speed only: the same actions as
    acting outside it, the training mode kept, and a training step afterwards is seen by
    the next evaluation."""
    policy = make_policy(architecture, config(), num_tasks=3)
    for task, embedding in enumerate(instructions(2, seed=21) if architecture == "t2s" else []):
        policy.add_task(task, embedding)  # task 1 shares tokens with task 0: acting gathers them
    policy.train()
    torch.manual_seed(3)
    outside = rollout(policy, 1, steps=5, greedy=False)[2]
    torch.manual_seed(3)
    with policy.acting(1):
        inside = rollout(policy, 1, steps=5, greedy=False)[2]
        assert not policy.training
    assert policy.training
    assert all(torch.equal(a, b) for a, b in zip(outside, inside))
    before = rollout(policy, 1, steps=1, greedy=True)[2][0]
    params = [p for p in policy.trainable_parameters() if p.requires_grad]
    policy.loss(policy.dummy_batch(2, 3), 1).backward()
    torch.optim.AdamW(params, lr=0.1).step()
    with policy.acting(1):
        after = rollout(policy, 1, steps=1, greedy=True)[2][0]
    assert not torch.equal(after, before)
    assert torch.equal(after, rollout(policy, 1, steps=1, greedy=True)[2][0])


@pytest.mark.parametrize("head", ["gmm", "mse"])
def test_act_returns_one_bounded_action_and_keeps_the_training_mode(head):
    torch.manual_seed(0)  # GMM actions are sampled
    policy = T2SPolicy(config(head=head), num_tasks=1)
    policy.add_task(0, instructions(1, seed=12)[0])
    policy.train()
    with torch.no_grad():  # wide, offset Gaussians: samples fall outside [-1, 1] before clamping
        policy.head_map.value_blocks[0].mul_(20.0)
    history, _, actions = rollout(policy, 0, steps=7, greedy=False)
    assert len(history.steps) == policy.config.history and history.batch()["proprio"].shape == (1, 4, 9)
    for action in actions:
        assert action.shape == (7,) and action.dtype == torch.float32
        assert bool(((action >= -1) & (action <= 1)).all())
    assert any(bool((action.abs() == 1).any()) for action in actions), "clamping was not exercised"
    assert policy.training


@pytest.mark.parametrize("head", ["gmm", "mse"])
@pytest.mark.parametrize("decay", [0.0, 0.5, -2.0, -200.0])
def test_temporal_ensembling_averages_the_overlapping_chunk_predictions(head, decay):
    c = config(head=head, chunk=3, ensemble_decay=decay)
    policy = T2SPolicy(c, num_tasks=1)
    policy.add_task(0, instructions(1, seed=13)[0])
    _, observations, actions = rollout(policy, 0, steps=6, greedy=True)
    language = instructions(1, seed=10)[0]
    chunks = []
    for step in range(len(observations)):  # what the policy predicts at each step, by hand
        window = observations[max(0, step + 1 - c.history): step + 1]
        batch = {k: torch.stack([o[k] for o in window])[None] for k in window[0]}
        out = outputs(policy, {"language": language[None], **batch}, 0)
        chunks.append(policy.head.predict({k: v[:, -1] for k, v in out.items()}, greedy=True)[0])
    for step, action in enumerate(actions):
        made = list(range(max(0, step - c.chunk + 1), step + 1))  # oldest first
        weights = torch.exp(-decay * torch.arange(len(made), dtype=torch.float64))  # -200: e^400, as float64
        expected = sum(w * chunks[s][step - s].double() for w, s in zip(weights, made)) / weights.sum()
        torch.testing.assert_close(action, expected.float().clamp(-1, 1))
    if decay == -200.0:  # the newest prediction alone: no ensembling, and no overflow on the way
        assert all(torch.equal(a, chunks[s][0].clamp(-1, 1)) for s, a in enumerate(actions))
    else:
        assert not torch.allclose(actions[-1], chunks[-1][0]), "ensembling changed nothing"


# ------------------------------------------------------------------ misuse

def test_misuse_is_a_clear_error():
    policy = T2SPolicy(config(), num_tasks=2)
    batch = policy.dummy_batch(2, 3)
    with pytest.raises(T2SError, match="add_task"):
        policy(batch, 0)
    with pytest.raises(T2SError, match="embedding"):
        policy.add_task(0, "put the bowl on the plate")
    policy.add_task(0, batch["language"][0])
    with pytest.raises(T2SError, match="agentview"):
        policy({**batch, "agentview": batch["agentview"][..., :10]}, 0)
    with pytest.raises(T2SError, match="history"):
        policy(policy.dummy_batch(1, 5), 0)
    with pytest.raises(T2SError, match="actions"):
        policy.loss({k: v for k, v in batch.items() if k != "actions"}, 0)
    with pytest.raises(T2SError, match="push"):
        policy.act(policy.new_history(batch["language"][0]), 0)
    with pytest.raises(T2SError, match="num_tasks"):
        T2SPolicy(config(), num_tasks=0)
    with pytest.raises(T2SError, match="profile"):
        PolicyConfig.profile("huge")
    with pytest.raises(T2SError, match="head"):
        PolicyConfig(head="diffusion")
    with pytest.raises(T2SError, match="chunk"):
        PolicyConfig(chunk=0)
    with pytest.raises(T2SError, match="ensemble_decay be finite"):
        PolicyConfig(ensemble_decay=float("-inf"))
