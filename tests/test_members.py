"""Issue 14: the member-batched engine (``common/members.py``, ``common/stacking.py``).

K models of one configuration train as one run whose networks hold the K members' weights stacked. What is checked:
member k equals the separate single-seed run within float32 rounding and with exactly its random stream, for every
algorithm and for the options whose arithmetic is per batch (cloning-weight and Q normalization, in-batch partners,
delayed and smoothed updates, ε / k-NN pairs, sampled targets); the process's generator is not touched; afterwards
every member is an ordinary model that trains on alone, or is stacked again, as if it had always trained alone.
"""

from __future__ import annotations

import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter, Logger
from torch import nn

from sb3_cbear import BEAR, CBEAR, HybridBEAR
from sb3_cbear.common.members import SINGLE, Members
from sb3_cbear.common.stacking import StackedLinear, stacked_models, train_together
from tests.algo_fixtures import pendulum_dataset, small_kwargs
from tests.member_checks import assert_member_close

STEPS = 5
SEEDS = [3, 0, 11]

# The halfcheetah.yml form (TD3+BC with the classifier's batch-normalized weights)
HALFCHEETAH_FORM = dict(backbone="td3", partners_in_batch=True, actor_max_grad_norm=None, critic_max_grad_norm=None)
CONFIGS = {
    "cbear-default": (CBEAR, {}),
    "cbear-halfcheetah-yaml": (CBEAR, HALFCHEETAH_FORM),
    "cbear-eq7-neighbor": (CBEAR, dict(actor_objective="eq7", pairing="neighbor", neighbor_epsilon=0.5, max_neighbors=4,
                                       q_weight=1.0)),
    "cbear-policy-pairs": (CBEAR, dict(pairing="policy")),
    "cbear-td3-knn": (CBEAR, dict(backbone="td3")),
    "cbear-sampled-target": (CBEAR, dict(n_target_samples=3, target_min_weight=0.75, q_weight=1.0)),
    # warm-up ends within the run: both of BEAR's actor losses, and a fast dual step so that log α moves
    "bear": (BEAR, dict(warmup_steps=2, alpha_learning_rate=0.05, critic_max_grad_norm=0.5, actor_max_grad_norm=0.5)),
    "hybrid": (HybridBEAR, {}),
}


def _kwargs(extra: dict) -> dict:
    kwargs = small_kwargs(**extra)
    kwargs.pop("seed")
    return kwargs


def _models(algo, extra: dict, seeds=SEEDS, dataset=None):
    dataset = pendulum_dataset() if dataset is None else dataset
    return [algo("MlpPolicy", dataset=dataset, seed=seed, **_kwargs(extra)) for seed in seeds], dataset


@pytest.mark.filterwarnings("ignore:pairing=.neighbor.. no state of the dataset")
@pytest.mark.parametrize("config", list(CONFIGS))
def test_each_member_is_its_single_seed_run(config):
    algo, extra = CONFIGS[config]
    models, dataset = _models(algo, extra)
    outer = th.get_rng_state()
    train_together(models, STEPS)
    assert th.equal(th.get_rng_state(), outer), "stacked training drew from the process's generator"
    for seed, member in zip(SEEDS, models, strict=True):
        assert_member_close(member, algo("MlpPolicy", dataset=dataset, seed=seed, **_kwargs(extra)).learn(STEPS))
    assert not th.equal(next(models[0].actor.parameters()), next(models[1].actor.parameters()))


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs a GPU: there members draw from CUDA generators seeded "
                    "with their models' seeds (stacking._member_generators), a path no CPU run takes")
@pytest.mark.filterwarnings("ignore:pairing=.neighbor.. no state of the dataset")
@pytest.mark.parametrize("config", ["cbear-default", "cbear-halfcheetah-yaml", "bear", "hybrid"])
def test_each_member_is_its_single_seed_run_on_cuda(config):
    algo, extra = CONFIGS[config]
    extra = {**extra, "device": "cuda"}
    models, dataset = _models(algo, extra)
    train_together(models, STEPS)
    for seed, member in zip(SEEDS, models, strict=True):
        assert_member_close(member, algo("MlpPolicy", dataset=dataset, seed=seed, **_kwargs(extra)).learn(STEPS))


def test_lead_model_gets_its_own_networks_back_even_after_an_error():
    models, _ = _models(CBEAR, {}, seeds=[0, 1])
    lead = models[0]
    own = {name: getattr(lead.policy, name) for name in lead._stacked_network_names()}
    with pytest.raises(RuntimeError, match="stop"), stacked_models(models) as stacked:
        assert stacked is lead and lead.policy.actor is not own["actor"] and lead._members.count == 2
        assert lead.policy.critic(th.zeros(6, 3), th.zeros(6, 1)).shape == (2, 6)  # 2 critics x (2 members x 3 rows)
        lead.train(1, 32)
        raise RuntimeError("stop")
    assert all(getattr(lead.policy, name) is module for name, module in own.items())
    assert lead._members is SINGLE and lead.actor is own["actor"]
    assert lead.classifier_constraint.classifier is own["classifier"]
    assert all(m.num_timesteps == 0 and m._n_updates == 1 for m in models)  # the step taken is every member's


@pytest.mark.parametrize("algo", [CBEAR, BEAR], ids=["cbear", "bear"])
def test_members_train_on_alone_or_stacked_again_as_if_always_alone(algo):
    extra = CONFIGS["bear"][1] if algo is BEAR else {}
    models, dataset = _models(algo, extra, seeds=[4, 7])
    train_together(models, 3)
    models[0].learn(2, reset_num_timesteps=False)  # alone
    models[1].learn(2, reset_num_timesteps=False)
    train_together(models, 2)  # stacked again, with two optimizers' states to stack
    for seed, member in zip([4, 7], models, strict=True):
        single = algo("MlpPolicy", dataset=dataset, seed=seed, **_kwargs(extra)).learn(3)
        single.learn(2, reset_num_timesteps=False)
        single.learn(2, reset_num_timesteps=True)
        assert_member_close(member, single)


def test_models_of_different_configurations_are_refused():
    dataset = pendulum_dataset()
    cbear = CBEAR("MlpPolicy", dataset=dataset, seed=0, **_kwargs({}))
    with pytest.raises(ValueError, match="one algorithm: model 0 is a CBEAR, model 1 a BEAR"):
        train_together([cbear, BEAR("MlpPolicy", dataset=dataset, seed=1, **_kwargs({}))], 1)
    with pytest.raises(ValueError, match="gamma is 0.99 in model 0 and 0.9 in model 1"):
        train_together([cbear, CBEAR("MlpPolicy", dataset=dataset, seed=1, **_kwargs(dict(gamma=0.9)))], 1)
    other_data = pendulum_dataset(seed=5)
    with pytest.raises(ValueError, match="one dataset; model 1's observation statistics"):
        train_together([cbear, CBEAR("MlpPolicy", dataset=other_data, seed=1, **_kwargs({}))], 1)
    assert cbear.num_timesteps == 0 and cbear._members is SINGLE
    ahead = CBEAR("MlpPolicy", dataset=dataset, seed=1, **_kwargs({})).learn(1)
    with pytest.raises(ValueError, match="lockstep: model 0 has taken 0 gradient steps .0 timesteps., model 1 1 .1."):
        train_together([cbear, ahead], 1)


def _member_generators(states):
    generators = []
    for state in states:
        generator = th.Generator()
        generator.set_state(state)
        generators.append(generator)
    return generators


def test_member_draws_are_each_generator_s_own_single_draws():
    th.manual_seed(1)
    states = [th.Generator().manual_seed(s).get_state() for s in (5, 6)]
    members = Members(_member_generators(states))
    like = th.empty(8, 3)
    drawn = [members.randn_like(like), members.rand((8,), like.device, th.float64), members.randint(50, 4, like.device)]
    for k, state in enumerate(states):
        outer = th.get_rng_state()
        th.set_rng_state(state)  # what a single model's _own_rng does
        alone = [th.randn_like(like[:4]), th.rand((4,), dtype=th.float64), th.randint(50, (4,))]
        th.set_rng_state(outer)
        for stacked, single in zip(drawn, alone, strict=True):
            assert th.equal(stacked[4 * k:4 * (k + 1)], single)


def test_row_layout_helpers_keep_each_member_s_rows_together():
    members = Members(_member_generators([th.get_rng_state()] * 3))
    a = th.arange(6.0).view(6, 1)  # 3 members x 2 rows
    b = 100 + th.arange(6.0).view(6, 1)
    joined = members.rows_cat([a, b])
    assert joined.view(-1).tolist() == [0, 1, 100, 101, 2, 3, 102, 103, 4, 5, 104, 105]
    first, second = members.rows_chunk(joined, 2)
    assert th.equal(first, a) and th.equal(second, b)
    x = th.tensor([1.0, 3.0, 10.0, 20.0, 0.0, 4.0])
    assert members.batch_mean(x).tolist() == [2.0, 2.0, 15.0, 15.0, 2.0, 2.0]
    assert members.member_means(x).tolist() == [2.0, 15.0, 2.0]
    assert members.per_row(th.tensor([1.0, 2.0, 3.0]), 6).tolist() == [1, 1, 2, 2, 3, 3]
    # one model: the plain torch calls
    assert th.equal(SINGLE.rows_cat([a, b]), th.cat([a, b])) and SINGLE.batch_mean(x).dim() == 0


def test_gradient_clipping_is_each_member_s_own():
    th.manual_seed(0)
    grads = [th.randn(3, 4, 5) * scale for scale in (0.1, 10.0)]  # 3 members; a stacked (3, 4, 5) and a (3, 7)
    grads[0][1] *= 100.0  # member 1 far above the threshold, the others not
    params = [th.zeros(3, 4, 5, requires_grad=True), th.zeros(3, 7, requires_grad=True)]
    params[0].grad, params[1].grad = grads[0].clone(), th.randn(3, 7)
    expected = []
    for k in range(3):
        alone = [th.zeros(4, 5, requires_grad=True), th.zeros(7, requires_grad=True)]
        alone[0].grad, alone[1].grad = params[0].grad[k].clone(), params[1].grad[k].clone()
        th.nn.utils.clip_grad_norm_(alone, 1.0)
        expected.append([p.grad for p in alone])
    Members(_member_generators([th.get_rng_state()] * 3)).clip_grad_norm_(params, 1.0)
    for k in range(3):
        th.testing.assert_close(params[0].grad[k], expected[k][0])
        th.testing.assert_close(params[1].grad[k], expected[k][1])


def test_a_diverging_member_stops_the_run_and_says_the_seeds_trained_together():
    from sb3_cbear.common.offline_algorithm import DivergenceError

    models, _ = _models(CBEAR, dict(learning_rate=1e30), seeds=[0, 1])
    with pytest.raises(DivergenceError, match=r"in seeds 0, 1 of the 2 seeds trained together"):
        train_together(models, 20)
    assert models[0]._members is SINGLE and all(m._n_updates == models[0]._n_updates for m in models)


class _Rows(KVWriter):
    """A logger output that keeps every row dumped: (step, {key: value})."""

    def __init__(self) -> None:
        self.rows: list[tuple[int, dict]] = []

    def write(self, key_values, key_excluded, step=0) -> None:
        self.rows.append((step, dict(key_values)))


def _captured(model) -> _Rows:
    rows = _Rows()
    model.set_logger(Logger(folder=None, output_formats=[rows]))
    return rows


def _train_values(rows: _Rows) -> list[tuple[int, dict]]:
    return [(step, {k: v for k, v in row.items() if k.startswith("train/")}) for step, row in rows.rows]


@pytest.mark.filterwarnings("ignore:pairing=.neighbor.. no state of the dataset")
@pytest.mark.parametrize("config", list(CONFIGS))
def test_each_member_s_log_is_its_single_seed_run_s_log(config):
    """member_loggers[k] gets member k's own training values: the rows its single run logs (float32 rounding apart),
    not the members' means; the means logger gets their mean."""
    algo, extra = CONFIGS[config]
    models, dataset = _models(algo, extra)
    members = [_Rows() for _ in models]
    means = _Rows()
    train_together(models, 6, log_interval=2, logger=Logger(folder=None, output_formats=[means]),
                   member_loggers=[Logger(folder=None, output_formats=[rows]) for rows in members])
    for seed, rows in zip(SEEDS, members, strict=True):
        single = algo("MlpPolicy", dataset=dataset, seed=seed, **_kwargs(extra))
        expected = _captured(single)
        single.learn(6, log_interval=2)
        got, want = _train_values(rows), _train_values(expected)
        assert [step for step, _ in got] == [step for step, _ in want] == [2, 4, 6]
        for (_, g), (_, w) in zip(got, want, strict=True):
            assert g.keys() == w.keys()
            for key in w:
                assert g[key] == pytest.approx(w[key], rel=1e-3, abs=1e-5), (config, seed, key)
    # the means row is the members' mean, value by value
    for i, (_, row) in enumerate(_train_values(means)):
        for key, value in row.items():
            assert value == pytest.approx(sum(_train_values(m)[i][1][key] for m in members) / len(members), rel=1e-6)
    # members differ: their logs are their own
    assert _train_values(members[0])[-1][1]["train/critic_loss"] != _train_values(members[1])[-1][1]["train/critic_loss"]


def test_member_loggers_are_checked():
    models, _ = _models(CBEAR, {}, seeds=[0, 1])
    with pytest.raises(ValueError, match=r"member_loggers must have one entry per model \(2\), got 1"):
        train_together(models, 2, member_loggers=[None])
    shared = Logger(folder=None, output_formats=[])
    with pytest.raises(ValueError, match=r"member_loggers\[0\] is the logger the members' means go to"):
        train_together(models, 2, logger=shared, member_loggers=[shared, None])


@pytest.mark.parametrize("algo", [CBEAR, BEAR])
def test_the_divergence_names_the_one_member_that_diverged(algo):
    """Member values are logged per member, so the error names the seed whose run broke, not the group."""
    from sb3_cbear.common.offline_algorithm import DivergenceError

    models, _ = _models(algo, {}, seeds=[3, 5, 7])
    with th.no_grad():
        next(models[1].policy.critic.parameters()).fill_(float("nan"))  # seed 5's critic only
    with pytest.raises(DivergenceError, match=r"critic_loss.* \(in seed 5 of the 3 seeds trained together\)"):
        train_together(models, 4, log_interval=2)


# ---------------------------------------------------------------------------------------------------------------
# member callbacks: train_together(..., callbacks=, callback_every=) (what `train --seeds` evaluates and saves with)
# ---------------------------------------------------------------------------------------------------------------
class _Snapshots(BaseCallback):
    """Every ``every`` calls: a copy of the model's actor weights and the step it was taken at."""

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every, self.taken = every, []

    def _on_step(self) -> bool:
        if self.n_calls % self.every == 0:
            weights = th.cat([p.detach().flatten().double() for p in self.model.actor.parameters()])
            self.taken.append((self.num_timesteps, self.model.num_timesteps, weights.clone()))
        return True


def _same_snapshots(member: _Snapshots, single: _Snapshots) -> None:
    assert [t[:2] for t in member.taken] == [t[:2] for t in single.taken]
    for (_, _, a), (_, _, b) in zip(member.taken, single.taken, strict=True):
        assert (a - b).abs().max() <= 1e-3 * b.abs().max()


@pytest.mark.parametrize("algo", [CBEAR, BEAR])
def test_member_callbacks_see_each_member_as_its_single_run_at_that_step(algo):
    # a learning-rate schedule: a segmented run that followed each segment's progress instead of the run's would
    # train with other rates and fail the comparison
    extra = dict(learning_rate=lambda progress: 1e-3 * progress)
    models, dataset = _models(algo, extra, seeds=[0, 1])
    callbacks = [_Snapshots(every=2), _Snapshots(every=2)]
    train_together(models, 6, callbacks=callbacks, callback_every=2)
    for seed, member, callback in zip([0, 1], models, callbacks, strict=True):
        single_callback = _Snapshots(every=2)
        single = algo("MlpPolicy", dataset=dataset, seed=seed, **_kwargs(extra)).learn(6, callback=single_callback)
        assert [t[:2] for t in callback.taken] == [(2, 2), (4, 4), (6, 6)]
        _same_snapshots(callback, single_callback)
        assert_member_close(member, single)
        assert callback.n_calls == 6


def test_a_member_callback_that_returns_false_stops_every_member_there():
    class StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.n_calls < 4

    models, _ = _models(CBEAR, {}, seeds=[0, 1])
    train_together(models, 10, callbacks=[None, StopAt()], callback_every=2)
    assert [m.num_timesteps for m in models] == [4, 4] and [m._n_updates for m in models] == [4, 4]


def test_the_group_logger_gets_the_training_values_and_model_0_keeps_its_own(tmp_path):
    from stable_baselines3.common.logger import configure

    models, _ = _models(CBEAR, {}, seeds=[0, 1])
    own = configure(str(tmp_path / "own"), ["csv"])
    models[0].set_logger(own)
    group = configure(str(tmp_path / "group"), ["csv"])
    train_together(models, 5, log_interval=2, callbacks=[None, None], callback_every=1, logger=group)
    group.close()
    own.close()
    assert models[0].logger is own
    rows = (tmp_path / "group" / "progress.csv").read_text().splitlines()
    assert "train/critic_loss" in rows[0].split(",")
    steps = [int(float(r.split(",")[rows[0].split(",").index("time/gradient_steps")])) for r in rows[1:]]
    assert steps == [2, 4, 5]  # every log_interval, then the rest at the end
    assert (tmp_path / "own" / "progress.csv").read_text() == ""


@pytest.mark.parametrize(("callbacks", "every", "words"), [
    ([None], 2, "one entry per model"),
    ([None, None], 0, "callback_every must be an integer >= 1"),
    ([None, None], None, "callback_every must be an integer >= 1"),
])
def test_bad_member_callbacks_are_refused(callbacks, every, words):
    models, _ = _models(CBEAR, {}, seeds=[0, 1])
    with pytest.raises(ValueError, match=words):
        train_together(models, 2, callbacks=callbacks, callback_every=every)


def test_a_stacked_layer_s_output_is_no_view_so_in_place_relu_costs_no_gradient_copy():
    layer = StackedLinear([nn.Linear(3, 4), nn.Linear(3, 4)])
    out = layer(th.randn(6, 3, requires_grad=True))
    assert out.shape == (6, 4) and not out._is_view()
    out.relu_()  # what the MLPs do: on a view, autograd would record CopySlices (a clone of the whole gradient)
    assert type(out.grad_fn).__name__ != "CopySlices"


def test_a_loss_or_logged_value_mixing_the_members_is_refused():
    """One value per member or an error: a mean over all members' rows would mix their runs (and their logs)."""
    members = Members([th.Generator().manual_seed(k) for k in range(3)])
    assert members.total(th.tensor([1.0, 2.0, 3.0])).item() == 6.0
    with pytest.raises(ValueError, match=r"one value per member, got shape \(\)"):
        members.total(th.tensor(6.0))
    models, _ = _models(CBEAR, {}, seeds=[0, 1])
    with stacked_models(models) as lead:
        with pytest.raises(ValueError, match=r"logged value 'critic_loss' must hold one value per stacked member \(2\)"):
            lead._accumulate({"critic_loss": th.tensor(1.0)})
    assert SINGLE.total(th.tensor(6.0)).item() == 6.0
