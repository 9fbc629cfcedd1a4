"""Argument checks at the door: every constructor and ``learn`` argument is checked before anything is built.

A bad value raises ``ValueError`` (``TypeError`` when the type is wrong) naming the owner, the argument, the value
and what is accepted, e.g. ``CBEAR: batch_size must be an integer >= 1, got 0``. The value is shown by
:func:`~sb3_cbear.common.messages.short_repr` (at most 200 characters, whatever its size). Each algorithm declares its checks
as a ``{argument: Check}`` table (``OFFLINE_CHECKS`` here, the algorithm's own beside its constructor) and calls
:func:`check_arguments` first thing in ``__init__``; ``tests/test_reliability_arguments.py`` fails when a constructor
gains an argument without a check, so the table cannot drift from the signature.
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import torch as th
from gymnasium import spaces

from sb3_cbear.common.messages import short_repr


class Check:
    """One argument's rule: ``check(owner, name, value)`` raises, or returns the value unchanged.

    :param accepts: the predicate (called only after the type test passed)
    :param describe: what is accepted, as it reads after "must be"
    :param types: the accepted Python types (``bool`` is never a number here)
    :param optional: ``None`` is accepted too
    """

    def __init__(self, accepts: Callable[[Any], bool], describe: str, types: tuple[type, ...], optional: bool = False):
        self.accepts, self.describe, self.types, self.optional = accepts, describe, types, optional

    def __call__(self, owner: str, name: str, value: Any) -> Any:
        if value is None and self.optional:
            return value
        expected = self.describe + (" or None" if self.optional else "")
        is_bool = isinstance(value, bool) and bool not in self.types
        if is_bool or not isinstance(value, self.types):
            raise TypeError(f"{owner}: {name} must be {expected}, got {short_repr(value)} ({type(value).__name__})")
        if not self.accepts(value):
            raise ValueError(f"{owner}: {name} must be {expected}, got {short_repr(value)}")
        return value


def _bounds_text(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    def shown(x: float) -> str:
        return str(x) if isinstance(x, int) else f"{x:g}"

    parts = []
    if low is not None:
        parts.append(f"{'>' if low_open else '>='} {shown(low)}")
    if high is not None:
        parts.append(f"{'<' if high_open else '<='} {shown(high)}")
    return " and ".join(parts)


def _within(x: float, low: float | None, high: float | None, low_open: bool, high_open: bool) -> bool:
    if low is not None and (x <= low if low_open else x < low):
        return False
    return not (high is not None and (x >= high if high_open else x > high))


def real(
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    optional: bool = False,
    allow_inf: bool = False,
) -> Check:
    """A real number in the given range; finite unless ``allow_inf`` (NaN never)."""
    bounds = _bounds_text(low, high, low_open, high_open)
    describe = "a " + ("" if allow_inf else "finite ") + "number" + (f" {bounds}" if bounds else "")

    def accepts(x: Any) -> bool:
        try:
            x = float(x)
        except OverflowError:  # an integer beyond a float's range (YAML reads 0x with 5000 digits as one)
            return False
        if math.isnan(x) or (math.isinf(x) and not allow_inf):
            return False
        return _within(x, low, high, low_open, high_open)

    return Check(accepts, describe, (numbers.Real,), optional)


def integer(low: int | None = None, high: int | None = None, optional: bool = False) -> Check:
    """An integer (Python or NumPy; not bool, not float) in the given range."""
    bounds = _bounds_text(low, high, False, False)
    return Check(
        lambda x: _within(int(x), low, high, False, False),
        "an integer" + (f" {bounds}" if bounds else ""),
        (numbers.Integral,),
        optional,
    )


def choice(*options: Any) -> Check:
    """One of the listed values (strings compared exactly)."""
    return Check(lambda x: x in options, "one of " + ", ".join(repr(o) for o in options), (type(options[0]),))


def flag(optional: bool = False) -> Check:
    """``True`` or ``False``."""
    return Check(lambda x: True, "True or False", (bool,), optional)


def learning_rate(optional: bool = False) -> Check:
    """A finite number > 0, or a schedule (a callable of the remaining progress), as SB3 takes it."""
    positive = real(0.0, low_open=True)

    def accepts(x: Any) -> bool:
        return callable(x) or positive.accepts(x)

    return Check(accepts, "a finite number > 0 or a schedule (callable)", (numbers.Real, Callable), optional)  # type: ignore[arg-type]


def device() -> Check:
    """A torch device (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"auto"``, ``th.device``)."""

    def accepts(x: Any) -> bool:
        if isinstance(x, th.device) or x == "auto":
            return True
        try:
            th.device(x)
        except (RuntimeError, ValueError, TypeError):
            return False
        return True

    return Check(accepts, "'auto', 'cpu', 'cuda', 'cuda:N' or a torch.device", (str, th.device))


def check_one_of(name: str, value: Any, options: tuple[str, ...]) -> None:
    """Refuse a value that is not one of ``options``: ``ValueError("<name> must be 'a', 'b' or 'c', got <value>")``
    (the check of a component's constructor, whose message names no owner; an algorithm's arguments use
    :func:`choice`)."""
    if value not in options:
        listed = ", ".join(repr(o) for o in options[:-1]) + f" or {options[-1]!r}"
        raise ValueError(f"{name} must be {listed}, got {short_repr(value)}")


def _layer_widths(x: Any) -> bool:
    return all(isinstance(w, numbers.Integral) and not isinstance(w, bool) and w >= 1 for w in x)


def layer_widths(optional: bool = False) -> Check:
    """A list of hidden-layer widths, each an integer >= 1 (``[]``: no hidden layer)."""
    return Check(_layer_widths, "a list of layer widths (integers >= 1)", (list, tuple), optional)


def _net_arch(x: Any) -> bool:
    if isinstance(x, dict):
        return set(x) == {"pi", "qf"} and all(isinstance(v, (list, tuple)) and _layer_widths(v) for v in x.values())
    return _layer_widths(x)


#: the rules of the policies' keyword arguments (``policy_kwargs``), checked before any network is built: a width of
#: -5 or a string where a class belongs would otherwise fail inside torch, naming neither policy_kwargs nor the key
POLICY_CHECKS: dict[str, Check] = {
    "actor_learning_rate": learning_rate(optional=True),
    "actor_weight_decay": real(0.0),
    "net_arch": Check(_net_arch, "a list of layer widths (integers >= 1) or {'pi': [...], 'qf': [...]}",
                      (list, tuple, dict), optional=True),
    "n_critics": integer(1),
    "classifier_net_arch": layer_widths(optional=True),
    "use_actor_target": flag(),
    "vae_net_arch": layer_widths(optional=True),
    "vae_latent_dim": integer(1, optional=True),
    "test_action": choice("mean", "argmax_q", "classifier"),
    "n_test_samples": integer(1),
    "optimizer_class": Check(lambda x: issubclass(x, th.optim.Optimizer), "a torch.optim.Optimizer class", (type,)),
    "optimizer_kwargs": Check(lambda x: all(isinstance(k, str) for k in x), "a dict of keyword arguments", (dict,),
                              optional=True),
    "normalize_images": flag(),
}


def policy_arguments(policy_class: type) -> set[str]:
    """The keyword arguments ``policy_class`` takes: its ``__init__``'s, and its bases' while an ``__init__`` passes
    ``**kwargs`` on (BEAR's policy sets one default and hands the rest to ``OfflinePolicy``)."""
    import inspect

    names: set[str] = set()
    for klass in policy_class.__mro__:
        if "__init__" not in vars(klass):
            continue
        parameters = inspect.signature(klass.__init__).parameters.values()
        names |= {p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
        if not any(p.kind is p.VAR_KEYWORD for p in parameters):
            break
    return names - {"self", "observation_space", "action_space", "lr_schedule"}


def check_policy_kwargs(owner: str, policy_class: type, policy_kwargs: Mapping[str, Any]) -> None:
    """Refuse ``policy_kwargs`` the policy does not take or whose values it cannot build networks from, naming
    ``policy_kwargs`` and the key: ``CBEAR: policy_kwargs['net_arch'] must be a list of layer widths ...``.

    :param policy_class: the algorithm's policy class
    :param policy_kwargs: the user's ``policy_kwargs``
    :raises TypeError: an argument the policy does not take, or a value of the wrong type
    :raises ValueError: a value out of range
    """
    takes = policy_arguments(policy_class)
    for key, value in policy_kwargs.items():
        if key not in takes:
            raise TypeError(f"{owner}: policy_kwargs[{short_repr(key)}]: not an argument of {policy_class.__name__} "
                            f"(it takes {', '.join(sorted(takes))})")
        if key in POLICY_CHECKS:
            POLICY_CHECKS[key](owner, f"policy_kwargs[{key!r}]", value)


#: the share of the machine's memory one model's networks, or one minibatch's activations, may need; more is refused
#: before anything is allocated (``net_arch: [100000, 100000]`` asks for some 40 GB per network)
MAX_MEMORY_FRACTION = 0.5
_FLOAT_BYTES = 4
# a trained parameter holds its weight, its gradient and Adam's two moments; a target network's only its weight
_TRAINED_PARAMETER_BYTES = 4 * _FLOAT_BYTES
# each layer's output is kept for the backward pass, and so is its gradient
_ACTIVATION_BYTES = 2 * _FLOAT_BYTES


_WIDTH_KEYS = ("net_arch", "classifier_net_arch", "vae_net_arch")


def machine_memory_bytes() -> int | None:
    """The machine's physical memory (``SC_PHYS_PAGES`` × ``SC_PAGE_SIZE``), or None where the OS does not say."""
    import os

    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def _mlp_size(in_dim: int, hidden: Any, out_dim: int) -> tuple[int, int]:
    """The parameters and the output units (summed over layers) of an MLP ``in_dim -> hidden... -> out_dim``."""
    widths = [in_dim, *[int(w) for w in hidden], out_dim]
    parameters = sum((a + 1) * b for a, b in zip(widths[:-1], widths[1:], strict=True))
    return parameters, sum(widths[1:])


def network_memory(obs_dim: int, action_dim: int, policy_kwargs: Mapping[str, Any], batch_size: int,
                   n_target_samples: int = 1) -> tuple[int, int]:
    """An estimate, from below, of the memory a model needs: its networks' parameters (the actor, the critic ensemble
    and its target, the classifier and the VAE where ``policy_kwargs`` gives their widths) and one minibatch's
    activations through all of them.

    :param obs_dim: the observation width
    :param action_dim: the action width
    :param policy_kwargs: the policy's keyword arguments (``net_arch``, ``n_critics``, ...; checked)
    :param batch_size: rows per minibatch
    :param n_target_samples: actions sampled per next state for the TD target (they multiply the rows)
    :return: the parameter bytes and the activation bytes
    """
    net_arch = policy_kwargs.get("net_arch") or [256, 256]
    pi_arch, qf_arch = (net_arch["pi"], net_arch["qf"]) if isinstance(net_arch, dict) else (net_arch, net_arch)
    n_critics = int(policy_kwargs.get("n_critics", 2))
    actor, actor_units = _mlp_size(obs_dim, pi_arch, 2 * action_dim)
    critic, critic_units = _mlp_size(obs_dim + action_dim, qf_arch, 1)
    trained, units = actor + n_critics * critic, actor_units + n_critics * critic_units
    for key, in_dim, out_dim in (("classifier_net_arch", obs_dim + 2 * action_dim, 1),
                                 ("vae_net_arch", obs_dim + action_dim, action_dim)):
        if policy_kwargs.get(key) is not None:
            size, size_units = _mlp_size(in_dim, policy_kwargs[key], out_dim)
            trained, units = trained + size, units + size_units
    parameter_bytes = _TRAINED_PARAMETER_BYTES * trained + _FLOAT_BYTES * n_critics * critic  # + the critics' target
    activation_bytes = _ACTIVATION_BYTES * int(batch_size) * max(1, int(n_target_samples)) * units
    return parameter_bytes, activation_bytes


def check_network_memory(owner: str, obs_dim: int, action_dim: int, policy_kwargs: Mapping[str, Any],
                         batch_size: int, n_target_samples: int = 1) -> None:
    """Refuse networks, or a minibatch, that would need more than :data:`MAX_MEMORY_FRACTION` of the machine's memory
    (estimated by :func:`network_memory`), before anything is allocated: the allocation would fail after minutes of
    swapping, or the kernel would kill the process.

    :raises ValueError: naming ``policy_kwargs`` / ``n_critics`` or ``batch_size``, the estimate and the limit
    """
    total = machine_memory_bytes()
    if total is None:
        return
    limit = MAX_MEMORY_FRACTION * total
    parameter_bytes, activation_bytes = network_memory(obs_dim, action_dim, policy_kwargs, batch_size,
                                                       n_target_samples)

    def gb(n: float) -> str:
        return f"{n / 1e9:.3g} GB"

    if parameter_bytes > limit:
        widths = ", ".join(f"{key}={short_repr(policy_kwargs[key])}" for key in _WIDTH_KEYS
                           if policy_kwargs.get(key) is not None) or "net_arch=[256, 256]"
        raise ValueError(
            f"{owner}: the networks of policy_kwargs ({widths}) and n_critics={policy_kwargs.get('n_critics', 2)} "
            f"would need about {gb(parameter_bytes)} for their parameters (weights, gradients, Adam's moments), more "
            f"than {MAX_MEMORY_FRACTION:.0%} of this machine's {gb(total)} of memory; use narrower layers or fewer critics")
    if activation_bytes > limit:
        raise ValueError(
            f"{owner}: batch_size={short_repr(batch_size)} (with n_target_samples={n_target_samples}) would need about "
            f"{gb(activation_bytes)} for one minibatch's activations, more than {MAX_MEMORY_FRACTION:.0%} of this "
            f"machine's {gb(total)} of memory; use a smaller batch_size")


def check_arguments(owner: str, checks: Mapping[str, Check], values: Mapping[str, Any]) -> None:
    """Apply every check whose argument is in ``values`` (arguments without a check pass untouched)."""
    for name, check in checks.items():
        if name in values:
            check(owner, name, values[name])


def resolve_part_settings(owner: str, parts: Mapping[str, str], tables: Mapping[str, Mapping[str, Mapping[str, Any]]],
                          given: Mapping[str, Any]) -> dict[str, Any]:
    """The settings of an algorithm built from parts (CBEAR's backbone, objective and pairing), each read by some parts
    only: a setting given (not None) that no chosen part reads is refused; one left None gets the default of the part
    that reads it, or stays None when none does.

    :param parts: the chosen part of each kind, e.g. ``{"backbone": "td3", "pairing": "knn"}``
    :param tables: for each kind, each part's settings with their defaults; a dict default is keyed by the chosen
        ``backbone`` (a setting whose default depends on the backbone, such as TD3+BC's α)
    :param given: the part settings as passed to the constructor
    :return: every setting of ``given``, resolved
    :raises ValueError: naming the setting, the parts that read it and the chosen combination
    """
    read: dict[str, Any] = {}
    for kind, chosen in parts.items():
        for name, default in tables[kind][chosen].items():
            read[name] = default[parts["backbone"]] if isinstance(default, dict) else default
    resolved = {}
    for name, value in given.items():
        if name in read:
            resolved[name] = read[name] if value is None else value
        elif value is not None:
            readers = [f"{kind}={part!r}" for kind, table in tables.items() for part, settings in table.items()
                       if name in settings]
            combination = ", ".join(f"{kind}={chosen!r}" for kind, chosen in parts.items())
            raise ValueError(f"{owner}: {name}={short_repr(value)} is a setting of {' or '.join(readers)}, which "
                             f"{combination} does not use; leave it out (or None)")
        else:
            resolved[name] = None
    return resolved


def unread_part_settings(parts: Mapping[str, str], tables: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> dict[str, str]:
    """The part settings the chosen parts do not read, each with the parts that would (``"backbone='sac'"``).

    :param parts: the chosen part of each kind; :param tables: as :func:`resolve_part_settings` takes them
    """
    read = {name for kind, chosen in parts.items() for name in tables[kind][chosen]}
    readers: dict[str, list[str]] = {}
    for kind, table in tables.items():
        for part, settings in table.items():
            for name in settings:
                if name not in read:
                    readers.setdefault(name, []).append(f"{kind}={part!r}")
    return {name: " or ".join(who) for name, who in readers.items()}


def warn_if_device_unavailable(owner: str, requested: Any) -> None:
    """SB3 falls back to the CPU without a word when CUDA is asked for and absent; say so."""
    if requested == "auto":
        return
    wanted = th.device(requested)
    if wanted.type == "cuda" and not th.cuda.is_available():
        warnings.warn(f"{owner}: device={requested!r} was requested but CUDA is not available; using the CPU", stacklevel=3)


def check_spaces(owner: str, observation_space: spaces.Space, action_space: spaces.Space, source: str) -> None:
    """The spaces an MLP offline policy supports: a non-empty flat ``Box`` of observations and of actions.

    :param source: where the spaces came from ("env", or the dataset's file), named in the error
    """
    for what, space in (("observation", observation_space), ("action", action_space)):
        if not isinstance(space, spaces.Box):
            raise ValueError(
                f"{owner}: {source} has a {type(space).__name__} {what} space ({space}); sb3_cbear supports continuous "
                f"Box {what}s only (there is no MultiInputPolicy or discrete-action policy here; flatten Dict "
                "observations with gymnasium.wrappers.FlattenObservation)"
            )
        if int(math.prod(space.shape)) == 0:
            raise ValueError(
                f"{owner}: {source} has an empty {what} space (shape {space.shape}); expected at least one dimension"
            )


# The arguments every offline algorithm takes (OfflineAlgorithm.__init__); subclasses add their own tables.
OFFLINE_CHECKS: dict[str, Check] = {
    "learning_rate": learning_rate(),
    "actor_learning_rate": learning_rate(optional=True),
    "batch_size": integer(1),
    "tau": real(0.0, 1.0, low_open=True),
    "gamma": real(0.0, 1.0),
    "n_critics": integer(1),
    "n_target_samples": integer(1),
    "target_min_weight": real(0.0, 1.0),
    "critic_max_grad_norm": real(0.0, low_open=True, optional=True),
    "actor_max_grad_norm": real(0.0, low_open=True, optional=True),
    "normalize_observations": flag(),
    "clip_dataset_actions": flag(),
    "policy_kwargs": Check(lambda x: True, "a dict", (dict,), optional=True),
    "tensorboard_log": Check(lambda x: True, "a folder path", (str,), optional=True),
    "verbose": integer(0, 2),
    "seed": integer(0, 2**32 - 1, optional=True),
    "device": device(),
}

# learn()'s arguments. total_timesteps is checked by check_total_timesteps (it accepts integral floats such as 1e5).
LEARN_CHECKS: dict[str, Check] = {
    "log_interval": integer(0),
    "tb_log_name": Check(lambda x: True, "a string", (str,)),
    "reset_num_timesteps": flag(),
    "progress_bar": flag(),
}


def check_total_timesteps(owner: str, total_timesteps: Any) -> int:
    """``learn``'s step count: an integer >= 1; a float is accepted only when integral (``1e5``), never rounded.

    :return: the count as an int
    """
    expected = "an integer >= 1 (gradient steps)"
    if isinstance(total_timesteps, bool) or not isinstance(total_timesteps, numbers.Real):
        raise TypeError(f"{owner}.learn: total_timesteps must be {expected}, got {short_repr(total_timesteps)}")
    value = float(total_timesteps)
    if not math.isfinite(value) or value != int(value) or value < 1:
        raise ValueError(f"{owner}.learn: total_timesteps must be {expected}, got {short_repr(total_timesteps)}")
    return int(value)
