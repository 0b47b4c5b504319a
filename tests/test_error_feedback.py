"""Top-k error feedback on the vehicle: nothing is lost over rounds, and the residual follows the model versions."""

from __future__ import annotations

import torch

from fedvru.client.error_feedback import TopkErrorFeedback
from fedvru.common.codec import decode_state

FRACTION = 0.25  # k = 2 of the 8 values of "w", 1 of the 3 of "b"


def _deltas(rounds: int) -> list[dict[str, torch.Tensor]]:
    generator = torch.Generator().manual_seed(0)
    return [
        {"w": torch.randn(2, 4, generator=generator), "b": torch.randn(3, generator=generator), "steps": torch.tensor([3])}
        for _ in range(rounds)
    ]


def _sum(states: list[dict[str, torch.Tensor]], name: str) -> torch.Tensor:
    return torch.stack([state[name] for state in states]).sum(dim=0)


def test_sent_deltas_plus_the_residual_sum_to_the_true_deltas() -> None:
    feedback = TopkErrorFeedback()
    deltas = _deltas(6)
    sent = [decode_state(feedback.encode(delta, base_version=version, topk_fraction=FRACTION)) for version, delta in enumerate(deltas)]
    assert all(int((message["w"] != 0).sum()) == 2 and int((message["b"] != 0).sum()) == 1 for message in sent)
    residual = feedback.residual(len(deltas), deltas[0])
    for name in ("w", "b"):
        assert torch.allclose(_sum(sent, name) + residual[name], _sum(deltas, name), atol=1e-6), name
        assert residual[name].abs().sum() > 0  # top-k left something out that is still owed
    assert "steps" not in residual and torch.equal(sent[-1]["steps"], torch.tensor([3]))  # integers go RAW, exactly
    # without feedback the same messages lose what top-k dropped, round after round
    plain = [decode_state(TopkErrorFeedback().encode(delta, base_version=0, topk_fraction=FRACTION)) for delta in deltas]
    assert not torch.allclose(_sum(plain, "w"), _sum(deltas, "w"), atol=1e-3)


def test_tensors_up_to_the_dense_limit_go_whole_and_owe_nothing() -> None:
    first, second = _deltas(2)
    feedback = TopkErrorFeedback()
    sent = decode_state(feedback.encode(first, base_version=1, topk_fraction=FRACTION, topk_dense_max_values=3))
    assert torch.equal(sent["b"], first["b"]) and int((sent["w"] != 0).sum()) == 2  # "b" has 3 values, "w" 8
    residual = feedback.residual(2, second)
    assert not residual["b"].any() and torch.allclose(residual["w"], first["w"] - sent["w"])


def test_a_delta_carries_the_residual_of_the_last_one_across_skipped_versions() -> None:
    first, second = _deltas(2)
    feedback = TopkErrorFeedback()
    sent = decode_state(feedback.encode(first, base_version=3, topk_fraction=FRACTION))
    left_out = {name: first[name] - sent[name] for name in ("w", "b")}
    assert all(torch.allclose(feedback.residual(9, second)[name], left_out[name]) for name in left_out)  # others' rounds in between


def test_a_retried_version_reuses_the_residual_its_failed_attempt_started_from() -> None:
    first, second, retry = _deltas(3)
    feedback = TopkErrorFeedback()
    feedback.encode(first, base_version=1, topk_fraction=FRACTION)
    carried_into_second = feedback.residual(2, second)
    feedback.encode(second, base_version=2, topk_fraction=FRACTION)
    # version 2 again: the attempt on it committed nothing, so its delta was never applied
    assert all(torch.equal(feedback.residual(2, retry)[name], carried_into_second[name]) for name in ("w", "b"))


def test_a_refused_delta_keeps_the_residual_it_carried() -> None:
    first, second, third = _deltas(3)
    feedback = TopkErrorFeedback()
    feedback.encode(first, base_version=1, topk_fraction=FRACTION)
    carried = feedback.residual(2, second)
    feedback.encode(second, base_version=2, topk_fraction=FRACTION)
    feedback.refused()
    assert all(torch.equal(feedback.residual(5, third)[name], carried[name]) for name in ("w", "b"))


def test_the_residual_is_dropped_for_an_older_version_another_model_or_a_reset() -> None:
    first, second = _deltas(2)
    feedback = TopkErrorFeedback()
    feedback.encode(first, base_version=7, topk_fraction=FRACTION)
    assert all(t.abs().sum() == 0 for t in feedback.residual(3, second).values())  # a server that started over
    other_model = {"w": torch.ones(4, 2), "b": torch.ones(3)}
    assert all(t.abs().sum() == 0 for t in feedback.residual(8, other_model).values())
    assert feedback.residual(8, second)["w"].abs().sum() > 0
    feedback.reset()
    assert all(t.abs().sum() == 0 for t in feedback.residual(8, second).values())
