"""Each loss term's share of the gradient on the planning heads and on the shared encoder.

A loss whose weighted terms differ by orders of magnitude in gradient leaves the small ones inert
whatever their value: this diagnostic makes that visible. For every weighted term (imitation,
lambda_1 x topology, lambda_2 x contingency) it takes the gradient of that term alone with
respect to a parameter group and reports its L2 norm and its share of the summed norms of all
terms on that group. The trainer records it at the first step and at the end of every epoch (the
training log and the model card).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Mapping, Sequence, Tuple

import torch
from torch import Tensor, nn

# Parameter groups, by name prefix / infix: the ego's planning heads (trunk, branch and their
# scores, every decoder layer's) and the scene encoder every head shares.
PARAMETER_GROUPS: Dict[str, Tuple[str, ...]] = {"planning": (".planning.",), "encoder": ("encoder.",)}


@dataclass(frozen=True)
class GradientShares:
    """Gradient norms and shares per (parameter group, loss term).

    :param norms: "group/term" -> L2 norm of that term's gradient on the group's parameters.
    :param shares: "group/term" -> norm / sum of the group's norms over the terms (0 when all are 0).
    """

    norms: Dict[str, float]
    shares: Dict[str, float]

    def flat(self, prefix: str) -> Dict[str, float]:
        """:param prefix: key prefix (e.g. "grad_share_step0"). :return: ``{prefix/group/term: share}``."""
        return {f"{prefix}/{k}": round(v, 4) for k, v in self.shares.items()}


def parameter_groups(model: nn.Module, groups: Mapping[str, Sequence[str]] = PARAMETER_GROUPS) -> Dict[str, list]:
    """:param model: the network. :param groups: group name -> name patterns (prefix ``x.`` or infix ``.x.``).
    :return: group name -> parameters that require grad and match."""
    out: Dict[str, list] = {}
    for group, patterns in groups.items():
        params = []
        for name, p in model.named_parameters():
            if not p.requires_grad:
                continue
            if any(name.startswith(pat) if not pat.startswith(".") else pat in f".{name}" for pat in patterns):
                params.append(p)
        out[group] = params
    return out


def gradient_shares(model: nn.Module, terms: Mapping[str, Tensor]) -> GradientShares:
    """Gradient norm and share of each weighted term on each parameter group.

    The graph of ``terms`` is kept (``retain_graph``), so the caller can still back-propagate the
    total afterwards.

    :param model: the network whose parameters the terms depend on.
    :param terms: term name -> weighted scalar term (e.g. ``{"contingency": lambda_2 * L_CL}``).
    :return: the norms and shares.
    """
    groups = parameter_groups(model)
    params = [p for ps in groups.values() for p in ps]  # one backward per term covers every group
    squares: Dict[str, Dict[str, float]] = {g: {} for g in groups}
    for name, term in terms.items():
        grads = torch.autograd.grad(term, params, retain_graph=True, allow_unused=True) if params and term.requires_grad else [None] * len(params)
        start = 0
        for group, ps in groups.items():
            part = grads[start : start + len(ps)]
            start += len(ps)
            squares[group][name] = sum(float((g.detach() ** 2).sum()) for g in part if g is not None)
    norms: Dict[str, float] = {}
    shares: Dict[str, float] = {}
    for group, per_term in squares.items():
        total = sum(v**0.5 for v in per_term.values())
        for name, sq in per_term.items():
            norms[f"{group}/{name}"] = sq**0.5
            shares[f"{group}/{name}"] = sq**0.5 / total if total > 0 else 0.0
    return GradientShares(norms, shares)


def card_fields(shares_by_when: Mapping[str, Mapping[str, float]]) -> Dict[str, float]:
    """Gradient shares as flat model-card fields, one row each in the card's training table.

    :param shares_by_when: when measured ("step0", "end") -> term -> share.
    :return: ``grad_share_<when>/<term>`` -> share rounded to 4 digits.
    """
    return {f"grad_share_{when}/{k}": round(float(v), 4) for when, shares in sorted(shares_by_when.items()) for k, v in shares.items()}


def weighted_terms(losses: Mapping[str, Tensor], topology_weight: float, contingency_weight: float) -> Dict[str, Tensor]:
    """The three weighted parts of the BeTopNet total.

    :param losses: ``betop_loss`` output (``imitation``, ``topology``, ``contingency``).
    :param topology_weight: lambda_1.
    :param contingency_weight: lambda_2.
    :return: name -> weighted term (their sum is the total).
    """
    return {
        "imitation": losses["imitation"],
        "topology": topology_weight * losses["topology"],
        "contingency": contingency_weight * losses["contingency"],
    }


__all__ = ["GradientShares", "PARAMETER_GROUPS", "gradient_shares", "parameter_groups", "weighted_terms"]
