"""Pattention and its T2S token pool: the no-forgetting invariant, the μ cap, checkpoints."""

from __future__ import annotations

import dataclasses
import io
import math

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from t2s import T2SError
from t2s.models import Pattention, PattentionConfig, add_task, token_report, trainable_parameters

EMBED = 384


class Stack(nn.Module):
    """Two Pattention layers with a non-parametric layer norm between: a tiny TPST-like model."""

    def __init__(self, num_tasks: int = 3, seed: int = 0, **config: object) -> None:
        super().__init__()
        common = dict(n_tokens=24, num_tasks=num_tasks, n_layers=2, **config)
        self.first = Pattention(PattentionConfig(d_in=8, d_out=16, seed=seed, **common))
        self.second = Pattention(PattentionConfig(d_in=16, d_out=4, seed=seed + 1, **common))

    def forward(self, x: Tensor, task: int) -> Tensor:
        return self.second(F.layer_norm(self.first(x, task), (16,)), task)


def task_embeddings(num_tasks: int, seed: int, spread: float = 0.3) -> list[Tensor]:
    """Correlated instruction embeddings (a common base plus noise), so that tasks share tokens."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(EMBED, generator=g)
    return [F.normalize(base + spread * torch.randn(EMBED, generator=g), dim=0) for _ in range(num_tasks)]


def train(model: nn.Module, task: int, params: list[nn.Parameter], steps: int = 8) -> None:
    """A few steps of the real optimizer (AdamW with weight decay) on random regression targets."""
    g = torch.Generator().manual_seed(100 + task)
    x, y = torch.randn(32, 8, generator=g), torch.randn(32, 4, generator=g)
    optimizer = torch.optim.AdamW(params, lr=1e-2, weight_decay=0.1)
    for _ in range(steps):
        optimizer.zero_grad()
        F.mse_loss(model(x, task), y).backward()
        optimizer.step()


@pytest.mark.parametrize("optimizer_over", ["task tokens", "all parameters"])
@pytest.mark.parametrize("guidance", ["language", "task_id", "naive"])
@pytest.mark.parametrize("normalisation", ["softmax", "l2_gelu"])
def test_training_a_new_task_leaves_earlier_tasks_bit_identical(normalisation, guidance, optimizer_over):
    torch.manual_seed(0)
    model = Stack(normalisation=normalisation, guidance=guidance, mu=0.5)
    probe = torch.randn(16, 8, generator=torch.Generator().manual_seed(7))
    for task, embedding in enumerate(task_embeddings(3, seed=1)):
        add_task(model, task, embedding)
        with torch.no_grad():
            before = [model(probe, t) for t in range(task + 1)]
        params = trainable_parameters(model)
        if optimizer_over == "all parameters":  # the AdamW trap (decay moves zero-grad parameters), at its worst
            model.requires_grad_(True)
            params = list(model.parameters())
        train(model, task, params)
        with torch.no_grad():
            after = [model(probe, t) for t in range(task + 1)]
        for old in range(task):
            assert torch.equal(before[old], after[old]), f"training task {task} changed task {old}"
        assert not torch.equal(before[task], after[task]), f"training task {task} did not change it"
    if guidance == "language":  # the test must exercise detached shared tokens
        assert any(row.shared > 0 for rows in token_report(model).values() for row in rows)


def test_trainable_parameters_are_exactly_the_current_tasks_fresh_tokens():
    model = Stack(mu=0.5)
    for task, embedding in enumerate(task_embeddings(3, seed=2)):
        add_task(model, task, embedding)
        layers = (model.first, model.second)
        expected = {id(p) for layer in layers for p in (layer.key_blocks[task], layer.value_blocks[task])}
        assert {id(p) for p in trainable_parameters(model)} == expected
        assert {id(p) for p in model.parameters() if p.requires_grad} == expected
        specific = sum(int((layer.owner == task).sum()) for layer in layers)
        assert sum(p.shape[0] for p in trainable_parameters(model)) == 2 * specific


def test_selection_sees_the_trained_keys_of_earlier_tasks():
    layer = Stack(mu=0.5).first
    layer.add_task(0, torch.randn(EMBED))
    keys_before = layer.pool_tokens()[0]
    with torch.no_grad():
        layer.key_blocks[0].add_(1.0)  # stands in for training
        layer.value_blocks[0].add_(1.0)
    keys, values = layer.pool_tokens()
    used = layer.owner == 0
    assert torch.equal(keys[used], layer.key_blocks[0]) and torch.equal(values[used], layer.value_blocks[0])
    assert torch.equal(keys[~used], keys_before[~used]) and not torch.equal(keys[used], keys_before[used])


def reference_selection(layer: Pattention, embedding: Tensor) -> set[int]:
    """The paper's selection steps, literally: top-j, drop the least similar shared, fill with unused."""
    c = layer.config
    similarity = F.cosine_similarity(layer.pool_tokens()[0], (embedding @ layer.projection)[None], dim=1).tolist()
    ranked = sorted(range(c.n_tokens), key=lambda t: -similarity[t])
    used = set(layer.global_mask.nonzero().flatten().tolist())
    selected = ranked[: c.tokens_per_task]
    cap = math.floor(c.mu * c.tokens_per_task + 1e-9)
    while len([t for t in selected if t in used]) > cap:
        shared = [t for t in selected if t in used]
        selected.remove(min(shared, key=lambda t: similarity[t]))
        selected.append(next(t for t in ranked if t not in used and t not in selected))
    return set(selected)


@pytest.mark.parametrize("mu", [0.0, 0.3, 0.5, 0.9, 1.0])
def test_mu_cap_and_fill_up_follow_the_rule_over_random_pools(mu):
    capped = 0
    for seed in range(8):
        g = torch.Generator().manual_seed(seed)
        num_tasks = int(torch.randint(2, 6, (1,), generator=g))
        per_task, spare = int(torch.randint(2, 12, (1,), generator=g)), int(torch.randint(0, 3, (1,), generator=g))
        n_tokens = num_tasks * per_task + spare  # n need not be a multiple of K
        torch.manual_seed(seed)
        layer = Pattention(PattentionConfig(d_in=6, d_out=5, n_tokens=n_tokens, num_tasks=num_tasks, mu=mu, seed=seed))
        j = layer.config.tokens_per_task
        cap = math.floor(mu * j + 1e-9)
        spread = float(torch.rand(1, generator=g)) * 2
        order = torch.randperm(num_tasks, generator=g).tolist()  # shuffled task order
        for task, embedding in zip(order, task_embeddings(num_tasks, seed, spread)):
            used = layer.global_mask.clone()
            expected = reference_selection(layer, embedding)
            layer.add_task(task, embedding)
            selected = layer.selection[task]
            assert set(selected.nonzero().flatten().tolist()) == expected
            assert int(selected.sum()) == j
            shared = int((selected & used).sum())
            assert shared <= cap
            assert torch.equal(layer.owner == task, selected & ~used), "specific tokens must be the fresh ones"
            capped += shared == cap and cap < j
    if mu < 1:
        assert capped > 0, "no draw reached the cap; the property was not exercised"


def test_naive_gives_every_task_its_own_fresh_tokens():
    layer = Pattention(PattentionConfig(d_in=4, d_out=4, n_tokens=12, num_tasks=3, guidance="naive"))
    for task in (2, 0, 1):
        layer.add_task(task)
    assert [row.shared for row in layer.report()] == [0, 0, 0]
    assert torch.equal(layer.selection.sum(dim=0), torch.ones(12, dtype=torch.long))
    assert layer.selection[1].nonzero().flatten().tolist() == [4, 5, 6, 7]


def test_task_id_guidance_ignores_the_instruction_and_is_seeded():
    config = PattentionConfig(d_in=6, d_out=6, n_tokens=20, num_tasks=4, guidance="task_id")
    a, b = Pattention(config), Pattention(config)
    b.load_state_dict(a.state_dict())
    a.add_task(1)
    b.add_task(1, torch.randn(EMBED))
    assert torch.equal(a.selection, b.selection)


def test_report_agrees_with_the_stored_selections():
    torch.manual_seed(3)
    layer = Pattention(PattentionConfig(d_in=8, d_out=8, n_tokens=40, num_tasks=5, mu=0.6))
    order = [3, 0, 4, 1, 2]
    for task, embedding in zip(order, task_embeddings(5, seed=3)):
        layer.add_task(task, embedding)
    report, j = layer.report(), layer.config.tokens_per_task
    assert [row.task for row in report] == order
    seen = torch.zeros(40, dtype=torch.bool)
    for row in report:
        selected = layer.selection[row.task]
        assert row.shared == int((selected & seen).sum())
        assert row.specific == j - row.shared == layer.key_blocks[row.task].shape[0]
        assert row.trainable_fraction == row.specific / j and row.pool_fraction == row.specific / 40
        seen |= selected
    assert torch.equal(seen, layer.global_mask)


@pytest.mark.parametrize("normalisation", ["softmax", "l2_gelu"])
def test_output_is_the_formula_over_the_selected_tokens(normalisation):
    torch.manual_seed(4)
    layer = Pattention(PattentionConfig(d_in=8, d_out=5, n_tokens=30, num_tasks=3, mu=0.5, normalisation=normalisation))
    for task, embedding in enumerate(task_embeddings(2, seed=4)):
        layer.add_task(task, embedding)
    x = torch.randn(7, 8)
    keys, values = layer.pool_tokens()
    k, v = keys[layer.selection[1]], values[layer.selection[1]]
    scores = x @ k.T
    if normalisation == "softmax":  # Tokenformer's n·softmax, with dot-product attention's 1/√d_in
        expected = 10 * (scores / math.sqrt(8)).softmax(-1) @ v
    else:
        expected = F.gelu(math.sqrt(10) * scores / scores.norm(dim=-1, keepdim=True)) @ v
    torch.testing.assert_close(layer(x, 1), expected)


def test_l2_gelu_key_scale_leaves_the_function_and_sets_only_how_fast_training_turns_the_keys():
    def layer(key_std: float) -> Pattention:
        torch.manual_seed(5)  # the same draws, scaled
        made = Pattention(PattentionConfig(d_in=8, d_out=4, n_tokens=12, num_tasks=1, key_std=key_std))
        made.add_task(0, task_embeddings(1, seed=5)[0])
        return made

    small, large = layer(0.02), layer(0.1)
    torch.testing.assert_close(small.key_blocks[0] * 5, large.key_blocks[0])
    x = torch.randn(16, 8)
    torch.testing.assert_close(small(x, 0), large(x, 0))  # Θ divides the scores by their norm
    for model in (small, large):
        optimizer = torch.optim.Adam(model.trainable_parameters(), lr=1e-2)
        for _ in range(5):
            optimizer.zero_grad()
            model(x, 0).square().mean().backward()
            optimizer.step()
    turned = [F.cosine_similarity(m.key_blocks[0], m.fresh_keys, dim=1).mean() for m in (small, large)]
    assert turned[0] < turned[1]  # Adam's steps are about lr whatever the size: small keys turn further


def test_frozen_tokens_are_gathered_once_and_follow_every_change_between_evaluations():
    """Inside ``frozen`` a task's gathered tokens are reused as they are; an evaluation
    after a training step, a restored block or a load gathers them afresh, so its output
    is the formula's exactly as if nothing were kept."""
    torch.manual_seed(5)
    layer = Pattention(PattentionConfig(d_in=8, d_out=5, n_tokens=30, num_tasks=3, mu=0.5))
    for task, embedding in enumerate(task_embeddings(2, seed=5)):
        layer.add_task(task, embedding)
    x = torch.randn(7, 8)

    def formula() -> Tensor:
        keys, values = layer.pool_tokens()
        return layer.theta(x @ keys[layer.selection[1]].T) @ values[layer.selection[1]]

    def evaluated() -> Tensor:
        with torch.no_grad(), layer.frozen(1):
            out = layer(x, 1)
            assert layer._frozen[1][0] is layer._frozen[1][0] and torch.equal(layer(x, 1), out)
        assert not layer._frozen, "leaving frozen() must drop the gathered copy"
        return out

    assert layer._shared_groups(1), "task 1 must share tokens for this test"
    first = evaluated()
    torch.testing.assert_close(first, formula())
    optimizer = torch.optim.AdamW(layer.trainable_parameters(), lr=0.1)
    layer(x, 1).square().sum().backward()
    optimizer.step()
    stepped = evaluated()
    assert not torch.equal(stepped, first)
    torch.testing.assert_close(stepped, formula())
    with torch.no_grad():
        layer.key_blocks[1].copy_(layer.key_blocks[1] * 2)  # as Algorithm.restore writes a snapshot back
    torch.testing.assert_close(evaluated(), formula())
    state = {k: v.clone() for k, v in layer.state_dict().items() if isinstance(v, Tensor)}
    state["_extra_state"] = layer.get_extra_state()
    layer.load_state_dict(state)
    torch.testing.assert_close(evaluated(), formula())


def test_l2_gelu_is_finite_on_an_all_zero_row():
    layer = Pattention(PattentionConfig(d_in=4, d_out=3, n_tokens=8, num_tasks=2, normalisation="l2_gelu"))
    layer.add_task(0, torch.randn(EMBED))
    x = torch.zeros(2, 4, requires_grad=True)
    out = layer(x, 0)
    out.sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(x.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in layer.trainable_parameters())


def checkpoint(module: nn.Module) -> dict:
    buffer = io.BytesIO()
    torch.save(module.state_dict(), buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


def test_state_dict_restores_selections_exactly_and_training_continues_identically():
    torch.manual_seed(5)
    model = Stack(num_tasks=4, mu=0.5, normalisation="l2_gelu")
    embeddings = task_embeddings(4, seed=5)
    for task in (2, 0):
        add_task(model, task, embeddings[task])
        train(model, task, trainable_parameters(model), steps=3)
    torch.manual_seed(99)  # a restored model must not depend on its own random init
    restored = Stack(num_tasks=4, mu=0.5, normalisation="l2_gelu", seed=123)
    restored.load_state_dict(checkpoint(model))
    probe = torch.randn(5, 8)
    for layer, twin in ((model.first, restored.first), (model.second, restored.second)):
        assert torch.equal(layer.selection, twin.selection) and torch.equal(layer.owner, twin.owner)
        assert layer.report() == twin.report()
    for task in (2, 0):
        assert torch.equal(model(probe, task), restored(probe, task))
    assert [p.shape for p in trainable_parameters(restored)] == [p.shape for p in trainable_parameters(model)]
    for twin in (model, restored):
        add_task(twin, 3, embeddings[3])
        train(twin, 3, trainable_parameters(twin), steps=3)
    assert torch.equal(model.first.selection, restored.first.selection)
    assert torch.equal(model(probe, 3), restored(probe, 3))


UNTRAINED = ("fresh_keys", "fresh_values", "projection", "task_embeddings")


def test_a_checkpoint_holds_no_untrained_value_and_they_follow_from_the_seed_alone():
    """The pool's unused tokens and the projection are most of a layer's bytes: they are drawn
    from the layer's seed, whatever torch's global random state, and never stored."""
    config = PattentionConfig(d_in=64, d_out=8, n_tokens=40, num_tasks=4, guidance="task_id")
    torch.manual_seed(1)
    layer = Pattention(config)
    torch.manual_seed(2)
    again, other = Pattention(config), Pattention(dataclasses.replace(config, seed=1))
    for name in UNTRAINED:
        assert torch.equal(getattr(layer, name), getattr(again, name))
        assert not torch.equal(getattr(layer, name), getattr(other, name))
    language = Pattention(dataclasses.replace(config, guidance="language"))
    assert torch.equal(language.fresh_keys, layer.fresh_keys), "the guidance changed the pool"
    layer.add_task(0)
    stored = checkpoint(layer)
    assert not set(UNTRAINED) & set(stored)
    stored_bytes = sum(v.numel() * v.element_size() for v in stored.values() if torch.is_tensor(v))
    pool_bytes = sum(getattr(layer, name).numel() * 4 for name in UNTRAINED)
    assert stored_bytes < pool_bytes / 2  # one task's 10 tokens of 40, plus the selection buffers


def test_a_checkpoint_from_before_the_pool_was_seeded_loads_the_pool_it_stored():
    """Older checkpoints hold the untrained values (then drawn from torch's global state):
    those are the run's, so they load, and the run continues as it would have."""
    embeddings = task_embeddings(3, seed=6)
    old = Pattention(PattentionConfig(d_in=8, d_out=4, n_tokens=24, num_tasks=3, mu=0.5))
    with torch.no_grad():
        for name in ("fresh_keys", "fresh_values", "projection"):
            getattr(old, name).copy_(torch.randn_like(getattr(old, name)))
    old.add_task(0, embeddings[0])
    stored = checkpoint(old)
    stored.update({name: getattr(old, name).clone() for name in ("fresh_keys", "fresh_values", "projection")})
    today = Pattention(old.config)
    today.load_state_dict(stored)
    for name in ("fresh_keys", "fresh_values", "projection"):
        assert torch.equal(getattr(today, name), getattr(old, name))
    old.add_task(1, embeddings[1])
    today.add_task(1, embeddings[1])
    assert torch.equal(old.selection, today.selection)


@pytest.mark.parametrize(
    "change", [{"n_tokens": 30}, {"num_tasks": 4}, {"d_in": 6}, {"d_out": 7}, {"normalisation": "softmax"}, {"mu": 0.9}]
)
def test_loading_into_another_configuration_is_a_clear_error(change):
    base = dict(d_in=8, d_out=5, n_tokens=24, num_tasks=3, mu=0.5)
    source = Pattention(PattentionConfig(**base))
    source.add_task(0, torch.randn(EMBED))
    target = Pattention(PattentionConfig(**{**base, **change}))
    (field,) = change
    with pytest.raises(T2SError, match=field):
        target.load_state_dict(checkpoint(source))


def test_misuse_is_a_clear_error():
    layer = Pattention(PattentionConfig(d_in=4, d_out=4, n_tokens=8, num_tasks=2))
    with pytest.raises(T2SError, match="add_task"):
        layer(torch.randn(2, 4), 0)
    with pytest.raises(T2SError, match="embedding"):
        layer.add_task(0)
    with pytest.raises(T2SError, match="out of range"):
        layer.add_task(2, torch.randn(EMBED))
    layer.add_task(0, torch.randn(EMBED))
    with pytest.raises(T2SError, match="already"):
        layer.add_task(0, torch.randn(EMBED))
    with pytest.raises(T2SError, match="n_tokens"):
        PattentionConfig(d_in=4, d_out=4, n_tokens=3, num_tasks=4)
    with pytest.raises(T2SError, match="mu"):
        PattentionConfig(d_in=4, d_out=4, n_tokens=8, num_tasks=2, mu=1.5)
