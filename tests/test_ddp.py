"""Training across processes: two CPU ranks under torch.distributed (gloo) against one process."""

import pytest
import torch

from benchmarks.ddp_training import run_training


@pytest.mark.slow
def test_two_gloo_ranks_agree_and_match_one_process():
    """Same data, same global batch: both ranks end with identical weights, and the loss (and weights) match a
    single-process run within float rounding (each rank's loss is weighed by its share of the entries)."""
    one = run_training(1, epochs=3, pairs_per_epoch=128, batch_size=64)
    two = run_training(2, epochs=3, pairs_per_epoch=128, batch_size=64)
    a, b = two[0]["state"], two[1]["state"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"ranks disagree on {k}"
    assert two[0]["history"]["train_loss"] == two[1]["history"]["train_loss"]
    for single, ddp in zip(one[0]["history"]["train_loss"], two[0]["history"]["train_loss"]):
        assert ddp == pytest.approx(single, rel=1e-4)
    for k in a:
        torch.testing.assert_close(a[k], one[0]["state"][k], rtol=1e-3, atol=1e-4)
    assert one[0]["history"]["train_loss"][-1] < one[0]["history"]["train_loss"][0]  # it did train
