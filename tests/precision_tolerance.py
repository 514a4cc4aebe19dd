"""The precision a test run computes in, and comparison tolerances derived from it.

``RUN_PRECISION`` is what every ``"auto"`` resolves to in this run: the hardware's choice, or
``$RICOL_TRL_PRECISION`` (CI runs the precision-sensitive tests, marked ``precision``, once with
each). Tests that compare two computations made in it take their tolerance from :func:`tolerance`:

* fp32: the test's own tight tolerance (rounding and summation order only, ~1e-7 relative);
* bf16: autocast keeps 8 significant bits (about 3 decimal digits), so every matrix product rounds
  its inputs by up to 2^-8 relative. Two computations of the same number that differ in batch
  shape, padding or packing round differently; their results agree to a few such steps of the
  values compared, not to fp32's 1e-5. ``BF16_STEPS`` rounding steps, relative to the largest
  magnitude compared (at least 1), bound them.
"""

from __future__ import annotations

import torch

from ricol_trl.scoring import preferred_precision

RUN_PRECISION = preferred_precision("cpu")
BF16_RESOLUTION = 2.0 ** -8
BF16_STEPS = 4


def tolerance(fp32: float, precision: str = RUN_PRECISION, scale: float = 1.0) -> float:
    """Absolute tolerance for comparing two computations made in ``precision`` on values of
    magnitude ``scale``: ``fp32`` in fp32, ``BF16_STEPS`` bf16 rounding steps of ``max(scale, 1)``
    in bf16."""
    if precision == "fp32":
        return fp32
    return max(fp32, BF16_STEPS * BF16_RESOLUTION * max(float(scale), 1.0))


def assert_close(actual: torch.Tensor, expected: torch.Tensor, fp32: float, precision: str = RUN_PRECISION) -> None:
    """``actual`` equals ``expected`` to :func:`tolerance` (finite entries; ``-inf`` pads must match)."""
    actual, expected = torch.as_tensor(actual).double(), torch.as_tensor(expected).double()
    finite = torch.isfinite(expected)
    assert torch.equal(finite, torch.isfinite(actual)), "different entries are infinite"
    scale = expected[finite].abs().max().item() if finite.any() else 1.0
    limit = tolerance(fp32, precision, scale)
    gap = (actual[finite] - expected[finite]).abs().max().item() if finite.any() else 0.0
    assert gap <= limit, f"max absolute difference {gap:.3g} > {limit:.3g} ({precision})"
