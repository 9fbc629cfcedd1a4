"""The algorithms this process knows, each by the policy class it declares: which algorithm saved a model zip.

Loading a zip with the wrong algorithm (``CBEAR.load`` on a BEAR model) is refused with the algorithm that saved it
(``this is a BEAR model: use BEAR.load``). The shared base cannot name the algorithms built on it without importing
them, so it asks this registry instead, which the algorithms fill themselves: every subclass of
:class:`~sb3_cbear.common.offline_algorithm.OfflineAlgorithm` that declares its own ``policy_aliases`` is registered
when its class is defined, that is, when its module is imported.

A zip names its policy class, and reading it imports that class's module, hence the algorithm's package
(``sb3_cbear/bear/__init__.py`` imports ``BEAR``): the algorithm that saved a file is registered by the time its
policy class has been read, whichever algorithm is loading it.
"""

from __future__ import annotations

from collections.abc import Iterable

#: policy class -> the algorithm that declared it (the first one, if several declare the same class)
_ALGORITHM_OF_POLICY: dict[type, type] = {}

#: the ``policy_aliases`` key of an algorithm's own policy
POLICY_ALIAS = "MlpPolicy"


def register_algorithm(algorithm: type) -> None:
    """Record ``algorithm`` as the owner of the policy class it declares (``policy_aliases["MlpPolicy"]``).

    An algorithm without one is not recorded; a policy class already recorded keeps its first owner, so that a
    subclass re-declaring its parent's policy does not take the parent's models.

    :param algorithm: an :class:`~sb3_cbear.common.offline_algorithm.OfflineAlgorithm` subclass
    """
    policy_class = policy_class_of(algorithm)
    if policy_class is not None:
        _ALGORITHM_OF_POLICY.setdefault(policy_class, algorithm)


def registered_algorithms() -> tuple[type, ...]:
    """Every registered algorithm, in the order they were registered."""
    return tuple(dict.fromkeys(_ALGORITHM_OF_POLICY.values()))


def policy_class_of(algorithm: type) -> type | None:
    """The policy class ``algorithm`` declares, or None.

    :param algorithm: an algorithm class, registered or not
    """
    policy_class = getattr(algorithm, "policy_aliases", {}).get(POLICY_ALIAS)
    return policy_class if isinstance(policy_class, type) else None


def algorithm_of_policy(policy_class: type, also: Iterable[type] = ()) -> type | None:
    """The algorithm a model with ``policy_class`` belongs to: among the registered ones and ``also``, the one whose
    declared policy class is the most specific base of ``policy_class`` (HybridBEAR's policy derives from CBEAR's,
    and is HybridBEAR's). None when no algorithm's policy is a base of it.

    :param policy_class: the policy class a model zip names
    :param also: algorithms to consider besides the registered ones (the one loading the file, which may be an
        unregistered subclass)
    """
    owners: dict[type, type] = dict(_ALGORITHM_OF_POLICY)
    for algorithm in also:
        declared = policy_class_of(algorithm)
        if declared is not None:
            owners.setdefault(declared, algorithm)
    bases = [declared for declared in owners if issubclass(policy_class, declared)]
    if not bases:
        return None
    return owners[max(bases, key=lambda declared: len(declared.__mro__))]
