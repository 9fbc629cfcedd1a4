"""Stacking K single models' networks and optimizers into one member-batched set, and writing them back.

See ``common/members.py`` for what makes the members independent runs. Here: a :class:`StackedLinear` for each
``nn.Linear`` of the K models' networks, ensemble layers K·C wide, and one optimizer over the stacked tensors whose
state is the K optimizers' states stacked the same way; a :class:`ParameterMap` remembers where each model's tensors
went, so the trained members are written back into ordinary single models.
"""

from __future__ import annotations

import contextlib
import copy
import inspect
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.type_aliases import MaybeCallback
from torch import nn

from sb3_cbear.common.members import SINGLE, Members
from sb3_cbear.common.networks import EnsembleLinear
from sb3_cbear.common.offline_algorithm import OfflineAlgorithm


class StackedLinear(nn.Module):
    """K ``nn.Linear`` layers of the same shape as one ``baddbmm``, on rows in K contiguous member blocks.

    Weights are (K, in, out) (each member's ``weight.T``), biases (K, 1, out): the layout of the critic ensemble's
    layers, which the profile found fastest.
    """

    def __init__(self, layers: Sequence[nn.Linear]) -> None:
        super().__init__()
        self.n_members = len(layers)
        self.in_features, self.out_features = layers[0].in_features, layers[0].out_features
        stack, _ = _linear_maps()
        with th.no_grad():
            self.weight = nn.Parameter(stack("weight", [layer.weight for layer in layers]))
            self.bias = nn.Parameter(stack("bias", [layer.bias for layer in layers]))

    def forward(self, x: th.Tensor) -> th.Tensor:
        """:param x: (K·N, in), member k's rows k·N … (k+1)·N − 1. :return: (K·N, out)"""
        out = th.baddbmm(self.bias, x.reshape(self.n_members, -1, self.in_features), self.weight)
        # Not ``out.view``: the MLPs' in-place ReLU on a view makes autograd clone and copy the whole gradient back
        # (CopySlices, ~4% of a K = 5 CBEAR step in the profile). ``_unsafe_view`` is the reshape torch's own matmul
        # returns: no view bookkeeping, safe here because baddbmm's backward never reads its output.
        return th.ops.aten._unsafe_view(out, (-1, self.out_features))


def _linear_maps() -> tuple[Callable, Callable]:
    """(stack, unstack) of an ``nn.Linear`` weight or bias into / out of a :class:`StackedLinear`'s."""

    def stack(name: str, tensors: list[th.Tensor]) -> th.Tensor:
        if name == "weight":
            return th.stack([t.t() for t in tensors]).contiguous()
        return th.stack(tensors).unsqueeze(1).contiguous()

    def unstack(name: str, stacked: th.Tensor, k: int) -> th.Tensor:
        return stacked[k].t() if name == "weight" else stacked[k, 0]

    return stack, unstack


def _ensemble_maps(n_members: int) -> tuple[Callable, Callable]:
    """(stack, unstack) of an ensemble layer's (C, …) tensors into / out of the K·C-wide stacked layer's."""

    def stack(name: str, tensors: list[th.Tensor]) -> th.Tensor:
        return th.cat(tensors).contiguous()

    def unstack(name: str, stacked: th.Tensor, k: int) -> th.Tensor:
        return stacked.view(n_members, -1, *stacked.shape[1:])[k]

    return stack, unstack


class ParameterMap:
    """Which stacked parameter holds which of the K single models' parameters, and how to move between them.

    Built by :func:`stack_module`; used to stack optimizer states the same way as the parameters, and to write the
    trained members back into their models.
    """

    def __init__(self) -> None:
        # (stacked parameter, its K single parameters, the tensor name, stack(name, list), unstack(name, stacked, k))
        self.entries: list[tuple[nn.Parameter, list[th.Tensor], str, Callable, Callable]] = []

    def add(self, stacked: nn.Parameter, singles: list[th.Tensor], name: str, stack: Callable, unstack: Callable) -> None:
        self.entries.append((stacked, singles, name, stack, unstack))

    def stack_like(self, stacked: th.Tensor, tensors: list[th.Tensor]) -> th.Tensor:
        """Stack K per-member tensors shaped as ``stacked``'s single parameters (e.g. Adam's moments)."""
        for param, _, name, stack, _ in self.entries:
            if param is stacked:
                return stack(name, tensors)
        raise KeyError("not a stacked parameter of this map")

    def unstack_like(self, stacked: th.Tensor, tensor: th.Tensor, k: int) -> th.Tensor:
        for param, _, name, _, unstack in self.entries:
            if param is stacked:
                return unstack(name, tensor, k)
        raise KeyError("not a stacked parameter of this map")

    @th.no_grad()
    def write_back(self) -> None:
        """Copy every member's trained slice into its model's parameter."""
        for stacked, singles, name, _, unstack in self.entries:
            for k, single in enumerate(singles):
                single.copy_(unstack(name, stacked, k))


def stack_module(modules: Sequence[nn.Module], members: Members, parameter_map: ParameterMap) -> nn.Module:
    """One module computing ``modules[k]`` on member k's rows, for every k, with stacked weights.

    A copy of ``modules[0]`` (without its optimizer) whose every ``nn.Linear`` is a :class:`StackedLinear` of the K
    modules' corresponding layers and whose ensemble layers are K·C wide; every submodule with a ``members`` attribute
    (the networks' random draws and row layout) gets ``members``. The modules themselves are left untouched.
    """
    first = modules[0]
    optimizer = first.__dict__.pop("optimizer", None)  # deepcopy would copy the optimizer and its state too
    try:
        stacked = copy.deepcopy(first)
    finally:
        if optimizer is not None:
            first.optimizer = optimizer
    linear_stack, linear_unstack = _linear_maps()
    ensemble_stack, ensemble_unstack = _ensemble_maps(len(modules))
    singles_by_name = [dict(m.named_modules()) for m in modules]
    for name, child in list(stacked.named_modules()):
        if hasattr(child, "members"):
            child.members = members
        counterparts = [named[name] for named in singles_by_name]
        if isinstance(child, nn.Linear):
            replacement = StackedLinear(counterparts)  # type: ignore[arg-type]
            _replace_submodule(stacked, name, replacement)
            for tensor_name in ("weight", "bias"):
                parameter_map.add(getattr(replacement, tensor_name), [getattr(c, tensor_name) for c in counterparts],
                                  tensor_name, linear_stack, linear_unstack)
        elif isinstance(child, EnsembleLinear):
            child.n_members = child.n_members * len(modules)
            for tensor_name in ("weight", "bias"):
                singles = [getattr(c, tensor_name) for c in counterparts]
                with th.no_grad():
                    setattr(child, tensor_name, nn.Parameter(ensemble_stack(tensor_name, singles)))
                parameter_map.add(getattr(child, tensor_name), singles, tensor_name, ensemble_stack, ensemble_unstack)
    return stacked


def _replace_submodule(root: nn.Module, name: str, replacement: nn.Module) -> None:
    parent_name, _, child_name = name.rpartition(".")
    parent = root.get_submodule(parent_name) if parent_name else root
    if not child_name:
        raise ValueError("a bare nn.Linear is not stacked through stack_module; wrap it in a module")
    setattr(parent, child_name, replacement)


def stack_optimizer(optimizers: Sequence[th.optim.Optimizer], stacked_params: list[nn.Parameter],
                    parameter_map: ParameterMap) -> th.optim.Optimizer:
    """One optimizer over ``stacked_params`` equal to the K given ones, state included (Adam is elementwise).

    The K optimizers must be of one class with one parameter group and the same settings (rates, betas, decay), and
    have taken the same number of steps: members train in lockstep.
    """
    first = optimizers[0]
    if any(len(o.param_groups) != 1 for o in optimizers):
        raise ValueError("stacking needs optimizers with one parameter group")
    settings = {key: value for key, value in first.param_groups[0].items() if key != "params"}
    for other in optimizers[1:]:
        if type(other) is not type(first) or {k: v for k, v in other.param_groups[0].items() if k != "params"} != settings:
            raise ValueError("stacked members need optimizers of the same class and settings")
    stacked = type(first)(stacked_params, **{k: v for k, v in settings.items() if k != "base_lr" and k != "initial_lr"})
    stacked.param_groups[0].update(settings)
    single_params = [o.param_groups[0]["params"] for o in optimizers]
    for i, param in enumerate(stacked_params):
        states = [o.state.get(params[i]) for o, params in zip(optimizers, single_params, strict=True)]
        if all(not s for s in states):
            continue
        if any(not s for s in states):
            raise ValueError("stacked members' optimizers must all have stepped (or none)")
        merged = {}
        for key, value in states[0].items():
            if isinstance(value, th.Tensor) and value.shape == single_params[0][i].shape and value.dim() > 0:
                merged[key] = parameter_map.stack_like(param, [s[key] for s in states])
            else:
                if any(not th.equal(th.as_tensor(s[key]), th.as_tensor(value)) for s in states):
                    raise ValueError(f"stacked members' optimizers differ in {key!r} (members train in lockstep)")
                merged[key] = value.clone() if isinstance(value, th.Tensor) else value
        stacked.state[param] = merged
    return stacked


def unstack_optimizer(stacked: th.optim.Optimizer, optimizers: Sequence[th.optim.Optimizer],
                      parameter_map: ParameterMap) -> None:
    """Write the stacked optimizer's state back into each member's optimizer (the inverse of :func:`stack_optimizer`)."""
    stacked_params = stacked.param_groups[0]["params"]
    for k, optimizer in enumerate(optimizers):
        params = optimizer.param_groups[0]["params"]
        for i, param in enumerate(stacked_params):
            state = stacked.state.get(param)
            if not state:
                continue
            single = {}
            for key, value in state.items():
                if isinstance(value, th.Tensor) and value.shape == param.shape and value.dim() > 0:
                    # contiguous: a stacked linear's slice is a transposed view, which the fused Adam kernel would
                    # read as if it were laid out as its parameter
                    single[key] = parameter_map.unstack_like(param, value, k).clone(memory_format=th.contiguous_format)
                else:
                    single[key] = value.clone() if isinstance(value, th.Tensor) else value
            optimizer.state[params[i]] = single


# ----------------------------------------------------------------------------------------------------------------
# whole models
# ----------------------------------------------------------------------------------------------------------------
# Run state a stacked training advances for every member alike (copied from the lead model to the others).
_RUN_COUNTERS = ("num_timesteps", "_n_updates", "_current_progress_remaining", "_total_timesteps",
                 "_num_timesteps_at_start", "_episode_num")


def _hyperparameter_names(algo_class: type) -> list[str]:
    """The constructor arguments of the algorithm and its bases, but the seed: what stacked members must share."""
    names: list[str] = []
    for cls in algo_class.__mro__:
        init = cls.__dict__.get("__init__")
        if init is None:
            continue
        for name in inspect.signature(init).parameters:
            if name not in ("self", "seed", "args", "kwargs", "_init_setup_model") and name not in names:
                names.append(name)
    return names


def _check_stackable(models: Sequence[OfflineAlgorithm]) -> None:
    """The models must be one configuration of one algorithm on one dataset, differing by their seed only."""
    lead = models[0]
    for k, model in enumerate(models[1:], start=1):
        if type(model) is not type(lead):
            raise ValueError(f"stacked members must be of one algorithm: model 0 is a {type(lead).__name__}, "
                             f"model {k} a {type(model).__name__}")
        for name in _hyperparameter_names(type(lead)):
            value, other = getattr(lead, name, None), getattr(model, name, None)
            if not isinstance(value, (bool, int, float, str, tuple, type(None))):
                continue  # schedules, spaces, the dataset: compared through what they make (statistics, shapes)
            if type(other) is not type(value) or other != value:
                raise ValueError(f"stacked members must share their configuration; {name} is {value!r} in model 0 "
                                 f"and {other!r} in model {k}")
        if model.device != lead.device:
            raise ValueError(f"stacked members must be on one device: model 0 is on {lead.device}, model {k} on "
                             f"{model.device}")
        if (model.num_timesteps, model._n_updates) != (lead.num_timesteps, lead._n_updates):
            raise ValueError(f"stacked members train in lockstep: model 0 has taken {lead._n_updates} gradient steps "
                             f"({lead.num_timesteps} timesteps), model {k} {model._n_updates} ({model.num_timesteps})")
        if model.policy_kwargs != lead.policy_kwargs:
            raise ValueError(f"stacked members must share their configuration; policy_kwargs differ between model 0 "
                             f"and model {k}")
        for stat in ("obs_mean", "obs_std"):
            if not th.equal(getattr(model.policy, stat), getattr(lead.policy, stat)):
                raise ValueError(f"stacked members must train on one dataset; model {k}'s observation statistics "
                                 f"({stat}) differ from model 0's")


def _member_generators(models: Sequence[OfflineAlgorithm]) -> list[th.Generator]:
    """Member k's generator, where model k's own training would draw from.

    CPU: the model's own torch stream (``OfflineAlgorithm._own_rng``). CUDA: a model draws from the process's CUDA
    generator, which its constructor seeds with its seed; a fresh model's stream is therefore that seed's (one that
    has trained already has no stream of its own to continue on CUDA, and is refused).
    """
    device = models[0].device
    generators = []
    for k, model in enumerate(models):
        generator = th.Generator(device=device)
        if device.type == "cpu":
            generator.set_state(model.torch_rng_state())
        elif model.num_timesteps == 0 and model.seed is not None:
            generator.manual_seed(int(model.seed))
        else:
            raise ValueError(f"stacked members on {device.type} must be fresh models built with a seed; model {k} has "
                             f"trained {model.num_timesteps} steps (seed {model.seed})")
        generators.append(generator)
    return generators


class _StackedModels:
    """The K models' networks, optimizers and own tensors stacked into ``models[0]``, and how to undo it."""

    def __init__(self, models: Sequence[OfflineAlgorithm], member_loggers: Sequence[Logger | None] | None = None) -> None:
        self.models, self.lead = list(models), models[0]
        self.generators = _member_generators(models)
        self.members = Members(self.generators, seeds=[m.seed for m in models], loggers=member_loggers)
        self.parameter_map = ParameterMap()
        names = self.lead._stacked_network_names()
        self.singles = {name: getattr(self.lead.policy, name) for name in names}
        self.stacked = {name: stack_module([getattr(m.policy, name) for m in models], self.members, self.parameter_map)
                        for name in names}
        self.single_optimizers = {name: [getattr(m.policy, name).optimizer for m in models]
                                  for name in names if getattr(self.singles[name], "optimizer", None) is not None}
        for name, optimizers in self.single_optimizers.items():
            self.stacked[name].optimizer = stack_optimizer(optimizers, list(self.stacked[name].parameters()),
                                                           self.parameter_map)
        # attribute -> (its K single tensors, the attribute of its optimizer or None, their K optimizers)
        self.own: dict[str, tuple[list[th.Tensor], str | None, list[th.optim.Optimizer]]] = {}
        for attribute, optimizer_attribute in self.lead._member_tensors().items():
            tensors = [getattr(m, attribute) for m in models]
            with th.no_grad():
                joined = th.cat([t.detach() for t in tensors]).requires_grad_(tensors[0].requires_grad)
            self.parameter_map.add(joined, tensors, attribute, *_ensemble_maps(len(models)))  # type: ignore[arg-type]
            optimizers = [getattr(m, optimizer_attribute) for m in models] if optimizer_attribute else []
            if optimizer_attribute:
                setattr(self.lead, optimizer_attribute, stack_optimizer(optimizers, [joined], self.parameter_map))
            self.own[attribute] = (tensors, optimizer_attribute, optimizers)
            setattr(self.lead, attribute, joined)
        for name, module in self.stacked.items():
            setattr(self.lead.policy, name, module)
        self.lead._bind_networks(self.members)

    def write_back(self) -> None:
        """Every member's weights, optimizer states, own tensors, stream and run counters into its model;
        ``models[0]`` gets its own networks back."""
        self.parameter_map.write_back()
        for name, optimizers in self.single_optimizers.items():
            unstack_optimizer(self.stacked[name].optimizer, optimizers, self.parameter_map)
        for name, module in self.singles.items():
            setattr(self.lead.policy, name, module)
        for attribute, (tensors, optimizer_attribute, optimizers) in self.own.items():
            if optimizer_attribute:
                unstack_optimizer(getattr(self.lead, optimizer_attribute), optimizers, self.parameter_map)
                setattr(self.lead, optimizer_attribute, optimizers[0])
            setattr(self.lead, attribute, tensors[0])
        self.lead._bind_networks(SINGLE)
        if self.lead.device.type == "cpu":
            for model, generator in zip(self.models, self.generators, strict=True):
                model._torch_rng_state = generator.get_state()
        for model in self.models[1:]:
            for counter in _RUN_COUNTERS:
                if hasattr(self.lead, counter):
                    setattr(model, counter, getattr(self.lead, counter))


@contextlib.contextmanager
def stacked_models(models: Sequence[OfflineAlgorithm],
                   member_loggers: Sequence[Logger | None] | None = None) -> Iterator[OfflineAlgorithm]:
    """Within the block, ``models[0]`` trains all K models at once: its policy holds the K models' networks stacked,
    its optimizers their optimizers, its random draws come from K generators, member k's from model k's own stream.
    Its logger gets the members' mean training values; ``member_loggers[k]``, where given, member k's own (the rows
    model k's single run would write).

    On exit (also after an error) every member's weights, optimizer states, own tensors (BEAR's log α), random
    stream and run counters are written back into its model, and ``models[0]`` has its own networks again: each
    model is then an ordinary model, as if trained alone. Members train on ``models[0]``'s dataset.
    """
    if len(models) < 1:
        raise ValueError("stacked_models needs at least one model")
    _check_stackable(models)
    models[0].ensure_replay_buffer()
    stack = _StackedModels(models, member_loggers)
    try:
        yield stack.lead
    finally:
        stack.write_back()


def train_together(models: Sequence[OfflineAlgorithm], total_timesteps: int, log_interval: int = 1000,
                   progress_bar: bool = False, callbacks: Sequence[MaybeCallback] | None = None,
                   callback_every: int | None = None, logger: Logger | None = None,
                   reset_num_timesteps: bool = True,
                   member_loggers: Sequence[Logger | None] | None = None) -> list[OfflineAlgorithm]:
    """``model.learn(total_timesteps)`` for every model, as one member-batched run (see :func:`stacked_models`).

    Logged training values: the members' means, written by ``models[0]`` to ``logger`` (default: its own logger)
    every ``log_interval`` steps; with ``logger`` given, ``models[0]``'s own logger is left to its callbacks, and the
    values since the last row are written as one more row at the end. ``member_loggers[k]`` (where not None) gets
    member k's own values at the same steps: the rows model k's own ``learn`` would log (``train/*`` and ``time/*``).

    Member callbacks: ``callbacks[k]`` (an SB3 callback, a list of them, or None) is model k's, as ``learn``'s
    ``callback`` argument would be. The members train in segments of ``callback_every`` steps; after each segment
    the members are written back and each member's callback gets the segment's ``on_step()`` calls, one per
    gradient step, on model k alone. A callback that acts on steps that are multiples of ``callback_every`` (an
    evaluation every ``eval_freq`` steps with ``callback_every`` dividing ``eval_freq``, a checkpoint) therefore
    sees model k exactly as the single run's callback would at that step; on the other steps it sees the model of
    the segment's end. A callback that returns False stops every member at the end of that segment (they train in
    lockstep). Re-stacking costs a copy of the weights and optimizer states per segment.

    :param callbacks: one per model, or None (no member callbacks: one segment)
    :param callback_every: gradient steps per segment, >= 1; required with ``callbacks``
    :param logger: where ``models[0]`` logs the members' means while stacked
    :param member_loggers: one per model, or None: where each member's own training values go (e.g. ``[m.logger for m
        in models]`` with a ``logger`` for the means)
    :param reset_num_timesteps: as ``learn``'s: count the run's steps from 0 (False: on from the models' count)
    """
    segment = _segment_length(len(models), total_timesteps, callbacks, callback_every)
    lead = models[0]
    _check_member_loggers(len(models), member_loggers, logger if logger is not None else lead.logger)
    start = 0 if reset_num_timesteps else lead.num_timesteps
    end = start + total_timesteps
    member_callbacks = [None if callbacks is None or callbacks[k] is None else model._init_callback(callbacks[k])
                        for k, model in enumerate(models)]
    for model, callback in zip(models, member_callbacks, strict=True):
        if callback is not None:
            model.start_time = time.time_ns()
            callback.on_training_start({"total_timesteps": end, "self": model}, {})
    full_run = _FullRunProgress(end)
    bar = _progress_bar(total_timesteps) if progress_bar else None
    try:
        done = 0
        while done < total_timesteps:
            steps = min(segment, total_timesteps - done)
            with stacked_models(models, member_loggers) as stacked, _logging_to(stacked, logger):
                stacked.learn(steps, callback=full_run, log_interval=log_interval,
                              reset_num_timesteps=reset_num_timesteps and done == 0)
            done += steps
            if bar is not None:
                bar.update(steps)
            go_on = True
            for callback in member_callbacks:
                if callback is not None:
                    go_on &= _replay_steps(callback, steps)
            if not go_on:
                break
    finally:
        if bar is not None:
            bar.close()
    if logger is not None and lead.has_unlogged_values():  # the training values since the last log row: one more row
        # stacked again (a copy of the weights, no step) so that the members' loggers get their own rows too
        with stacked_models(models, member_loggers) as stacked, _logging_to(stacked, logger):
            stacked.dump_logs()
    for callback in member_callbacks:
        if callback is not None:
            callback.on_training_end()
    return list(models)


def _check_member_loggers(n_models: int, member_loggers: Sequence[Logger | None] | None, means_logger: Logger) -> None:
    """One entry per model, none of them the logger the members' means go to (it would get two rows a step)."""
    if member_loggers is None:
        return
    if len(member_loggers) != n_models:
        raise ValueError(f"train_together: member_loggers must have one entry per model ({n_models}), got "
                         f"{len(member_loggers)}")
    for k, member_logger in enumerate(member_loggers):
        if member_logger is not None and member_logger is means_logger:
            raise ValueError(f"train_together: member_loggers[{k}] is the logger the members' means go to; give "
                             "train_together a logger= of its own for the means")


def _segment_length(n_models: int, total_timesteps: int, callbacks: Sequence[MaybeCallback] | None,
                    callback_every: Any) -> int:
    """The steps of one stacked segment: the whole run without member callbacks, else ``callback_every``."""
    if callbacks is None:
        return total_timesteps
    if len(callbacks) != n_models:
        raise ValueError(f"train_together: callbacks must have one entry per model ({n_models}), got {len(callbacks)}")
    if not isinstance(callback_every, int) or isinstance(callback_every, bool) or callback_every < 1:
        raise ValueError(f"train_together: callback_every must be an integer >= 1 with callbacks, "
                         f"got {callback_every!r}")
    return callback_every


@contextlib.contextmanager
def _logging_to(model: OfflineAlgorithm, logger: Logger | None) -> Iterator[None]:
    """``model`` logs to ``logger`` within the block (None: to its own); its own logger is back after."""
    if logger is None:
        yield
        return
    own = model._logger, model._custom_logger
    model.set_logger(logger)
    try:
        yield
    finally:
        model._logger, model._custom_logger = own


class _FullRunProgress(BaseCallback):
    """Segments of one run: each segment's ``learn`` follows the whole run's schedule (progress remaining from the
    run's first to its last step), as one ``learn(total_timesteps)`` would, not the segment's."""

    def __init__(self, end: int) -> None:
        super().__init__()
        self.end = end

    def _on_training_start(self) -> None:
        self.model._total_timesteps = self.end
        self.model._update_current_progress_remaining(self.model.num_timesteps, self.end)

    def _on_step(self) -> bool:
        return True


def _replay_steps(callback: BaseCallback, steps: int) -> bool:
    """A segment's ``on_step()`` calls, after the segment (the model holds the segment's last weights)."""
    for _ in range(steps):
        if not callback.on_step():
            return False
    return True


def _progress_bar(total: int) -> Any:
    """One bar for the whole run (SB3's: tqdm with rich), advanced a segment at a time."""
    from tqdm.rich import tqdm

    return tqdm(total=total)
