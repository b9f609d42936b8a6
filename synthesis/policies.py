"""Policy artifacts: one loader, dispatching on the artifact's declared kind.

Every policy densnav writes is a self-describing artifact whose header names its kind
(``schema = "densnav.<kind>"``). :func:`load_policy` reads the header once and hands the
artifact to the loader registered for that kind; an unknown kind is an error naming the known
ones. A new controller kind registers with one line::

    register_policy_kind("chain_controller", ChainController.from_artifact)

Registered here: ``"chain_controller"`` (the chain program's feedback,
:class:`~synthesis.chain.controller.ChainController`), ``"clock_chain_controller"`` (the clock
program's u(x, t), :class:`~synthesis.clock.controller.ClockChainController`),
``"controller"`` (the paper program's, :class:`~synthesis.controller.DensityController`)
and ``"stabilized_controller"`` (the stabilised policies, whose header's ``policy.kind``
names the class: :data:`STABILIZED_POLICIES`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from densnav_data.artifact import Artifact, header_fields, read_artifact
from densnav_data.errors import DensnavError
from synthesis.absorbing import STABILIZED_KIND, StabilizedController
from synthesis.alternating import PolynomialFeedback
from synthesis.chain.controller import ChainController
from synthesis.clock.controller import KIND as CLOCK_KIND
from synthesis.clock.controller import ClockChainController
from synthesis.controller import DensityController

PolicyLoader = Callable[[Artifact], Any]

#: artifact kind -> loader ``loader(artifact) -> policy``
POLICY_KINDS: dict[str, PolicyLoader] = {}

#: ``policy.kind`` in a ``"stabilized_controller"`` header -> ``from_dict``
STABILIZED_POLICIES: dict[str, Callable[[dict[str, Any]], Any]] = {
    "stabilized_density_feedback": StabilizedController.from_dict,
    "polynomial_feedback": PolynomialFeedback.from_dict,
}

__all__ = ["POLICY_KINDS", "STABILIZED_POLICIES", "load_policy", "register_policy_kind",
           "save_policy"]


def register_policy_kind(kind: str, loader: PolicyLoader) -> None:
    """Make :func:`load_policy` read artifacts of ``kind`` with ``loader(artifact)``."""
    POLICY_KINDS[kind] = loader


def load_policy(path: str | os.PathLike) -> Any:
    """The policy stored at ``path``, read by the loader of the artifact's declared kind.

    Raises
    ------
    DensnavError
        If the file is not a densnav artifact or its kind is not a registered policy kind.
    """
    art = read_artifact(path)
    loader = POLICY_KINDS.get(art.kind)
    if loader is None:
        raise DensnavError(f"{path}: artifact kind {art.kind!r} is not a policy; policy kinds: "
                           f"{sorted(POLICY_KINDS)}")
    with header_fields(path, art.kind):
        return loader(art)


def save_policy(policy: Any, path: str | os.PathLike, overwrite: bool = True) -> Path:
    """Write any densnav policy as its own artifact kind (``policy.save``)."""
    return Path(policy.save(path, overwrite=overwrite))


def _load_stabilized(art: Artifact) -> Any:
    d = art.header.get("policy") or {}
    from_dict = STABILIZED_POLICIES.get(str(d.get("kind")))
    if from_dict is None:
        raise DensnavError(f"{art.path}: stabilised policy kind {d.get('kind')!r} is unknown; "
                           f"known: {sorted(STABILIZED_POLICIES)}")
    policy = from_dict(d)
    policy.provenance = dict(art.header.get("provenance") or {})
    return policy


register_policy_kind("chain_controller", ChainController.from_artifact)
register_policy_kind(CLOCK_KIND, ClockChainController.from_artifact)
register_policy_kind("controller", DensityController.from_artifact)
register_policy_kind(STABILIZED_KIND, _load_stabilized)
