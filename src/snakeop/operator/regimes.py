"""The regime head: several candidate correction fields and a classifier that commits to one.

Where the teacher's labels form competing solution types (docs/results.md §10: below
κ ≈ 1.35 the labels shorten the wave, ΔA < 0; from κ ≈ 1.5 they lengthen it, Δφ > 0), a
regression head trained on squared error learns their blend, a correction neither type
asked for, and on absolute error their median, often no correction at all. A model with
``regimes = R > 1`` outputs R candidate fields and R regime logits and *commits*: its
output is the candidate of the largest logit, so it never sends a blend of two regimes.

Layout: the operator's last pointwise layer gives, per body point, R·K field values
(regime r's K channels at r·K … r·K + K − 1) and R logit contributions, averaged over the
body into the regime logits; the recurrent baseline's head gives R·K·n_joints values and
R logits.

Training (`regime_loss`) is relaxed multiple-choice learning: each label is assigned to
the candidate that fits it best (the winner); the winner is trained on the full Eq. 4
objective, every candidate on ``eps`` of its own fit (no candidate is left untrained), and
the logits by cross-entropy towards the winner, weighed by ``lambda_regime``; model
selection uses this objective on the validation labels (the committed output's squared
error, logged as ``val_fit``/``val_mse``, prefers a blend where the regimes cannot be told
apart: the blend's error is smaller than a wrong commitment's). At
initialisation every candidate is the zero field (the untrained model stays the pure
serpenoid), and the tie goes to regime 0; the candidates separate as they learn.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["split_regimes", "commit", "fit_errors", "winners", "cross_entropy", "check_regimes", "MAX_REGIMES"]

#: The most candidate fields a model may carry.
MAX_REGIMES = 8


def check_regimes(regimes: object) -> None:
    """``regimes`` must be an int in [1, `MAX_REGIMES`] (ValueError naming it otherwise)."""
    if not isinstance(regimes, int) or isinstance(regimes, bool) or not 1 <= regimes <= MAX_REGIMES:
        raise ValueError(f"regimes={regimes!r} must be an integer in [1, {MAX_REGIMES}]")


def split_regimes(z: torch.Tensor, n_out: int, regimes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The operator's per-point raw outputs (B, S, R·K + R) → (fields (B, R, K, S), logits (B, R))."""
    b, s, _ = z.shape
    fields = z[..., : regimes * n_out].reshape(b, s, regimes, n_out).permute(0, 2, 3, 1)
    return fields, z[..., regimes * n_out:].mean(dim=1)


def commit(fields: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """The candidate of the largest logit per sample: (B, R, K, S), (B, R) → (B, K, S)."""
    idx = torch.argmax(logits, dim=1)
    return fields[torch.arange(fields.shape[0], device=fields.device), idx]


def fit_errors(u_all: torch.Tensor, target: torch.Tensor, bounds: torch.Tensor,
               mask: torch.Tensor | None = None) -> torch.Tensor:
    """Per-candidate mean squared error in units of the bounds (the fit term): (B, R)."""
    b = bounds[None, None, :, None]
    err = u_all / b - target[:, None] / b  # the order of `composite_loss`'s terms, to the last bit
    if mask is None:
        return (err * err).mean(dim=(2, 3))
    m = mask[:, None, :, None]
    n_lab = (mask.sum(dim=1) * err.shape[3]).clamp_min(1.0)[:, None]
    return (err * err * m).sum(dim=(2, 3)) / n_lab


def winners(errors: torch.Tensor) -> torch.Tensor:
    """The best-fitting candidate per sample (ties: the lowest index): (B, R) → (B,)."""
    return torch.argmin(errors.detach(), dim=1)


def cross_entropy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-sample cross-entropy of the regime logits towards the winners: (B,)."""
    return F.cross_entropy(logits, target, reduction="none")
