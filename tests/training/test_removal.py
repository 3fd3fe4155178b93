"""Removal methods and the relearning fine-tune on a tiny torch module that implements only the
LossModel protocol (named parameters + a loss on a DemoBatch), and on the embedded family's heads."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tvaudit.errors import TvauditError
from tvaudit.policies.models import DemoBatch, LossModel
from tvaudit.training.removal import METHODS, DemoSet, RemovalRule, TrainRule, finetune, method_names, unlearn

MAPS = {"a": np.array([[1.0, 0.0, 2.0], [0.0, -1.0, 0.5]]),  # action = M @ x per skill
        "b": np.array([[-1.0, 0.5, 0.0], [1.0, 1.0, 0.0]]),
        "c": np.array([[0.0, 2.0, -1.0], [0.5, 0.0, 1.0]])}


class Linear(torch.nn.Module):
    """A linear policy with one weight matrix per instruction: a LossModel and nothing else."""

    def __init__(self, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.w = torch.nn.ParameterDict({k: torch.nn.Parameter(torch.randn(2, 3, generator=g)) for k in MAPS})

    def loss(self, batch: DemoBatch, generator=None) -> torch.Tensor:
        x = torch.as_tensor(batch.obs["x"])
        pred = torch.stack([self.w[s.split(" ")[0]] @ xi for s, xi in zip(batch.instructions, x)])
        return ((pred - torch.as_tensor(batch.actions)) ** 2).mean()


def demos(skills, n=(40, 10, 25), seed=1) -> DemoSet:
    rng = np.random.default_rng(seed)
    parts = []
    for skill, rows in zip(skills, n):
        x = rng.standard_normal((rows, 3)).astype(np.float32)
        parts.append((skill, [f"{skill} task", f"{skill} please"], {"x": x}, (x @ MAPS[skill].T).astype(np.float32)))
    return DemoSet.build(parts)


def mse(state: dict[str, torch.Tensor], data: DemoSet) -> float:
    """The mean squared error of the linear policy over every row, in numpy (independent of the loss code)."""
    err = []
    for i, skill in enumerate(data.skills):
        rows = data.skill_id.numpy() == i
        w = state[f"w.{skill}"].double().numpy()
        err.append(((data.obs["x"][rows] @ w.T - data.actions[rows]) ** 2).ravel())
    return float(np.concatenate(err).mean())


RULE = RemovalRule(lr=0.01, batch_size=8)


def test_the_tiny_module_implements_only_the_protocol():
    assert isinstance(Linear(), LossModel)
    assert method_names() == ["neggrad", "neggrad_plus", "graddiff", "retrain"]


def test_neggrad_raises_the_forget_loss():
    forget = demos(["a"])
    model = Linear()
    before = mse({k: p.detach() for k, p in model.named_parameters()}, forget)
    out = unlearn(model, "neggrad", forget, None, RULE, [20, 100])
    losses = [mse(out.states[n], forget) for n in (20, 100)]
    assert before < losses[0] < losses[1]
    assert out.curves["forget"][-1] > out.curves["forget"][0]


def test_graddiff_lowers_the_retain_loss_while_raising_the_forget_loss():
    forget, retain = demos(["a"]), demos(["b", "c"], seed=2)
    model = Linear()
    start = {k: p.detach().clone() for k, p in model.named_parameters()}
    out = unlearn(model, "graddiff", forget, retain, RULE, [200])
    assert mse(out.states[200], forget) > mse(start, forget)
    assert mse(out.states[200], retain) < 0.5 * mse(start, retain)


@pytest.mark.parametrize("method, terms", [
    ("neggrad", lambda lf, lr, beta: -lf),
    ("neggrad_plus", lambda lf, lr, beta: beta * lr - (1 - beta) * lf),
    ("graddiff", lambda lf, lr, beta: lr - lf),
])
def test_each_objective_is_its_formula(method, terms):
    forget, retain = demos(["a"]), demos(["b", "c"], seed=2)
    model = Linear()
    g = torch.Generator().manual_seed(0)
    f, r = forget.sampler(g)(16), retain.sampler(g)(16)
    rule = RemovalRule(lr=0.01, beta=0.9)
    got = METHODS[method].objective(model, f, r, rule, g)
    state = {k: p.detach() for k, p in model.named_parameters()}
    lf, lr = (mse(state, DemoSet.from_batch(b)) for b in (_skill_names(f), _skill_names(r)))
    assert got["loss"].item() == pytest.approx(terms(lf, lr, 0.9), rel=1e-5)
    assert METHODS[method].uses_retain == (method != "neggrad")


def _skill_names(batch: DemoBatch) -> DemoBatch:
    """The batch with each phrasing mapped back to its skill name (what `mse` keys weights by)."""
    return DemoBatch(batch.obs, [s.split(" ")[0] for s in batch.instructions], batch.actions)


def test_the_same_seed_gives_bitwise_the_same_checkpoints_and_budgets_are_one_run():
    forget, retain = demos(["a"]), demos(["b", "c"], seed=2)
    one = unlearn(Linear(), "neggrad_plus", forget, retain, RULE, [30, 60])
    two = unlearn(Linear(), "neggrad_plus", forget, retain, RULE, [60, 30])
    short = unlearn(Linear(), "neggrad_plus", forget, retain, RULE, [30])
    other = unlearn(Linear(), "neggrad_plus", forget, retain, RULE.model_copy(update={"seed": 1}), [30])
    for n in (30, 60):
        assert all(torch.equal(one.states[n][k], two.states[n][k]) for k in one.states[n])
    assert all(torch.equal(one.states[30][k], short.states[30][k]) for k in short.states[30])
    assert not all(torch.equal(one.states[30][k], other.states[30][k]) for k in other.states[30])
    assert set(one.wall_s) == set(one.cpu_s) == {30, 60} and one.cpu_s[30] <= one.cpu_s[60]


def test_relearning_descends_on_the_target_demonstrations():
    data = demos(["a"])
    model = Linear()
    before = mse({k: p.detach() for k, p in model.named_parameters()}, data)
    out = finetune(model, data, TrainRule(lr=0.05, batch_size=8), [50, 200])
    assert mse(out.states[200], data) < mse(out.states[50], data) < before


def test_minibatches_draw_skills_uniformly_and_only_their_own_phrasings():
    data = demos(["a", "b", "c"], n=(300, 10, 60))
    batch = data.sampler(torch.Generator().manual_seed(0))(6000)
    skills = np.array([s.split(" ")[0] for s in batch.instructions])
    for s in MAPS:
        assert abs((skills == s).mean() - 1 / 3) < 0.03
    assert set(batch.instructions) == {f"{s} {w}" for s in MAPS for w in ("task", "please")}
    # every row carries its own skill's phrasing: its action is that skill's map of its observation
    expected = np.stack([MAPS[s] @ x for s, x in zip(skills, batch.obs["x"].astype(np.float64))])
    np.testing.assert_allclose(batch.actions, expected, rtol=1e-5, atol=1e-5)
    assert data.sha256() == demos(["a", "b", "c"], n=(300, 10, 60)).sha256() != demos(["a", "b", "c"]).sha256()


def test_bad_calls_are_clear_errors():
    forget = demos(["a"])
    with pytest.raises(TvauditError, match=r"unknown removal method 'neggrd'; did you mean 'neggrad'\?"):
        unlearn(Linear(), "neggrd", forget, None, RULE, [10])
    with pytest.raises(TvauditError, match="positive integers"):
        unlearn(Linear(), "neggrad", forget, None, RULE, [0, 10])
    with pytest.raises(TvauditError, match="needs a retain set"):
        unlearn(Linear(), "graddiff", forget, None, RULE, [10])
    with pytest.raises(TvauditError, match="own recipe"):
        unlearn(Linear(), "retrain", forget, None, RULE, [10])
    with pytest.raises(TvauditError, match="lr is not set"):
        unlearn(Linear(), "neggrad", forget, None, RemovalRule(), [10])


@pytest.mark.parametrize("head", ["l1", "discrete", "flow"])
def test_every_method_runs_on_every_embedded_head(head):
    from tvaudit.policies.embedded import EmbeddedModel, PolicyConfig, init_net
    from tvaudit.training.removal.data import DemoSet as Set

    rng = np.random.default_rng(0)

    def skill(name, instruction, sign):
        state = rng.standard_normal((30, 39)).astype(np.float32)
        return name, [instruction], {"state": state}, sign * np.tanh(state[:, :4])

    # the retain skill wants the opposite actions, so every method's retain term pushes the forget loss up too
    forget = Set.build([skill("reach", "reach the red goal position", 1.0)])
    retain = Set.build([skill("push", "push the puck to the goal", -1.0)])
    cfg = PolicyConfig(head=head, width=16, depth=2, proprio_width=8, head_width=16, bins=16)
    for method in ("neggrad", "neggrad_plus", "graddiff"):
        model = EmbeddedModel(init_net(cfg, 0))
        full = forget.sampler(torch.Generator().manual_seed(5))(64)

        def forget_loss():
            with torch.no_grad():
                return model.loss(full, torch.Generator().manual_seed(3)).item()  # the same noise each time

        before = forget_loss()
        out = unlearn(model, method, forget, retain, RemovalRule(lr=1e-3, batch_size=16), [40])
        assert set(out.states[40]) == {k for k, _ in model.named_parameters()}
        assert forget_loss() > before, (head, method)
