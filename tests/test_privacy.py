"""Client-level differential privacy: clipping, noise, the accountant, sampling, persistence and the budget."""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import dp_accounting
import pytest
import torch
from dp_accounting import pld, rdp

from fedvru.common.config import ConfigError, load_config
from fedvru.common.data.datasets import GivenWindows
from fedvru.common.training.privacy import clip_update, l2_norm, private_update
from fedvru.server import driver as driver_module
from fedvru.server.app import create_service, initial_model_state
from fedvru.server.config import ServerConfig
from fedvru.server.driver import RoundDriver
from fedvru.proto import tensor_pb2
from fedvru.server.memory_fleet import InMemoryFleet, VirtualVehicle, run_in_memory
from fedvru.server.messages import round_config_message
from fedvru.server.privacy import (
    COUNT_NOISE_FRACTION,
    DpAggregator,
    PrivacyMechanism,
    PrivacySettings,
    RoundPlan,
    RoundPrivacy,
    distributed_update_norm_bound,
    epsilon_spent,
    privacy_settings,
)
from fedvru.server.selection import poisson_sample
from fedvru.server.store import ClientRecord
from fedvru.server.strategy import ClientFitSettings
from fedvru.server.telemetry import ServerTelemetry
from conftest import walker_windows

pytestmark = pytest.mark.timeout(300)

HPARAMS_JSON = '{"hidden_dim": 16, "embedding_dim": 8}'


def _delta(seed: int, scale: float) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return {"w": torch.randn(40, 7, generator=generator) * scale, "b": torch.randn(13, generator=generator) * scale}


def _settings(**overrides: object) -> PrivacySettings:
    values: dict[str, object] = dict(
        noise_multiplier=1.0, clip_norm=1.0, delta=1e-5, target_epsilon=None, mode="central", sampling_rate=1.0, quorum=1
    )
    return PrivacySettings(**{**values, **overrides})  # type: ignore[arg-type]


# -- clipping and noise ------------------------------------------------------------------------


@pytest.mark.parametrize("scale", [1e-3, 0.05, 1.0, 30.0])
def test_clipped_updates_have_norm_at_most_c_and_small_ones_are_untouched(scale: float) -> None:
    delta = _delta(1, scale)
    clipped, norm = clip_update(delta, 0.8)
    assert norm == pytest.approx(l2_norm(delta))
    assert l2_norm(clipped) <= 0.8 * (1 + 1e-6)
    if norm <= 0.8:
        assert all(torch.equal(clipped[name], delta[name]) for name in delta)
    else:  # scaled as a whole: the direction over all tensors is kept
        assert l2_norm(clipped) == pytest.approx(0.8, rel=1e-6)
        assert torch.allclose(clipped["w"] / clipped["b"][0], delta["w"] / delta["b"][0])


def test_the_server_clips_every_update_and_divides_by_the_expected_count() -> None:
    reference = {name: torch.zeros_like(t) for name, t in _delta(0, 1.0).items()}
    aggregator = DpAggregator(
        reference, clip_norm=0.5, expected_count=4.0, noise_stddev=0.0, server_clips=True, generator=torch.Generator()
    )
    huge, small = _delta(2, 100.0), _delta(3, 1e-3)
    aggregator.add(huge, num_examples=1000)  # a vehicle that did not clip, with many examples: still one vote of norm C
    aggregator.add(small, num_examples=1)
    result = aggregator.result()
    expected = {name: (huge[name] * (0.5 / l2_norm(huge)) + small[name]) / 4.0 for name in huge}
    assert all(torch.allclose(result[name], expected[name], atol=1e-7) for name in expected)
    assert aggregator.within_clip == 1  # the huge one was clipped, the small one was not


def test_the_noise_on_the_sum_has_standard_deviation_z_times_c() -> None:
    z, clip_norm = 1.3, 0.7
    mechanism = PrivacyMechanism(_settings(noise_multiplier=z, clip_norm=clip_norm), [], None)
    reference = {"w": torch.zeros(50_000), "b": torch.zeros(10_000)}
    plan = mechanism.plan(fleet_size=1)
    assert isinstance(plan, RoundPlan)
    draws = []
    for _ in range(5):  # 300,000 draws over five rounds' aggregators sharing the generator
        aggregator = mechanism.aggregator(reference, plan.stats())
        aggregator.add({name: torch.zeros_like(t) for name, t in reference.items()}, 1)
        draws.append(torch.cat([t.flatten() for t in aggregator.result().values()]) * plan.expected_count)
    noise = torch.cat(draws)
    assert noise.std().item() == pytest.approx(z * clip_norm, rel=0.01)
    assert abs(noise.mean().item()) < 0.01 * z * clip_norm
    assert not torch.equal(draws[0], draws[1])  # each round draws afresh


def test_distributed_mode_vehicles_add_shares_that_sum_to_z_times_c_over_the_quorum() -> None:
    z, clip_norm, quorum = 2.0, 0.5, 4
    mechanism = PrivacyMechanism(_settings(noise_multiplier=z, clip_norm=clip_norm, mode="distributed", quorum=quorum), [], None)
    plan = mechanism.plan(fleet_size=10)
    assert isinstance(plan, RoundPlan)
    base = ClientFitSettings(0.0, 1, 8, 1e-3, "raw", 0.01, "delta")
    settings = mechanism.fit_settings(base, plan.stats())
    assert settings.dp_clip_norm == clip_norm
    assert settings.dp_noise_stddev == pytest.approx(z * clip_norm / math.sqrt(quorum))
    message = round_config_message(settings)
    assert (message.dp_clip_norm, message.dp_noise_stddev) == pytest.approx((clip_norm, settings.dp_noise_stddev))
    zero = {"w": torch.zeros(100_000)}
    shares = sum(private_update(zero, clip_norm, settings.dp_noise_stddev)["w"] for _ in range(quorum))
    assert shares.std().item() == pytest.approx(z * clip_norm, rel=0.02)
    aggregator = mechanism.aggregator(zero, plan.stats())
    big = {"w": torch.full((100_000,), 0.01)}
    aggregator.add(big, 1)  # the server adds nothing and cannot re-clip noised updates: it trusts the vehicles
    assert torch.allclose(aggregator.result()["w"], big["w"] / plan.expected_count)


# -- the accountant ----------------------------------------------------------------------------


def _library_epsilon(q: float, z: float, rounds: int, delta: float) -> float:
    accountant = rdp.RdpAccountant()
    accountant.compose(
        dp_accounting.SelfComposedDpEvent(dp_accounting.PoissonSampledDpEvent(q, dp_accounting.GaussianDpEvent(z)), rounds)
    )
    return accountant.get_epsilon(delta)


@pytest.mark.parametrize(("q", "z", "rounds", "field_notes_epsilon"), [(0.01, 1.0, 1000, 2.101), (0.1, 1.0, 100, 7.904)])
def test_epsilon_is_the_library_s_and_the_field_notes_figure(q: float, z: float, rounds: int, field_notes_epsilon: float) -> None:
    ours = epsilon_spent([RoundPrivacy(q, z)] * rounds, 1e-5)
    assert ours == _library_epsilon(q, z, rounds, 1e-5)
    assert round(ours, 3) == field_notes_epsilon


def test_the_pld_accountant_gives_the_library_s_and_the_field_notes_figure() -> None:
    accountant = pld.PLDAccountant()
    accountant.compose(
        dp_accounting.SelfComposedDpEvent(dp_accounting.PoissonSampledDpEvent(0.1, dp_accounting.GaussianDpEvent(1.0)), 100)
    )
    ours = epsilon_spent([RoundPrivacy(0.1, 1.0)] * 100, 1e-5, "pld")
    assert ours == accountant.get_epsilon(1e-5)
    assert round(ours, 3) == 7.047  # tighter than RDP's 7.904 for the same rounds
    assert privacy_settings(ServerConfig(insecure=True, dp_noise_multiplier=1.0, dp_accountant="pld")).accountant == "pld"


def test_the_accountant_s_left_out_orders_do_not_flood_the_log(caplog: pytest.LogCaptureFixture) -> None:
    """At q = 0.2 dp-accounting warns for each small RDP order it leaves out; the bound is the same without them."""
    with caplog.at_level("WARNING"):
        ours = epsilon_spent([RoundPrivacy(0.2, 0.9)] * 10, 1e-5)
    assert not [record for record in caplog.records if "converge" in record.getMessage()]
    assert ours == _library_epsilon(0.2, 0.9, 10, 1e-5)


def test_rounds_of_different_sampling_rates_compose() -> None:
    rounds = [RoundPrivacy(0.05, 1.1)] * 30 + [RoundPrivacy(0.1, 1.1)] * 20
    accountant = rdp.RdpAccountant()
    for q, n in ((0.05, 30), (0.1, 20)):
        accountant.compose(
            dp_accounting.SelfComposedDpEvent(dp_accounting.PoissonSampledDpEvent(q, dp_accounting.GaussianDpEvent(1.1)), n)
        )
    assert epsilon_spent(rounds, 1e-5) == pytest.approx(accountant.get_epsilon(1e-5), rel=1e-12)
    assert epsilon_spent(rounds[:30], 1e-5) < epsilon_spent(rounds, 1e-5)
    assert epsilon_spent([], 1e-5) == 0.0


def test_the_budget_refuses_a_round_that_would_exceed_it() -> None:
    one_round = epsilon_spent([RoundPrivacy(0.5, 1.0)], 1e-5)
    two_rounds = epsilon_spent([RoundPrivacy(0.5, 1.0)] * 2, 1e-5)
    mechanism = PrivacyMechanism(_settings(sampling_rate=0.5, target_epsilon=(one_round + two_rounds) / 2), [], None)
    plan = mechanism.plan(fleet_size=20)
    assert isinstance(plan, RoundPlan) and plan.epsilon_if_committed == one_round and plan.expected_count == 10.0
    aggregator = mechanism.aggregator({"w": torch.zeros(3)}, plan.stats())
    aggregator.add({"w": torch.ones(3)}, 1)
    assert mechanism.spend(aggregator)["epsilon"] == one_round
    refusal = mechanism.plan(fleet_size=20)
    assert isinstance(refusal, str) and "budget" in refusal and f"{two_rounds:.3f}" in refusal


# -- adaptive clipping -------------------------------------------------------------------------


def test_adaptive_clipping_moves_c_geometrically_towards_the_quantile() -> None:
    z = 1.0
    mechanism = PrivacyMechanism(_settings(noise_multiplier=z, adaptive_clipping=True, clip_learning_rate=0.2), [], None)
    expected_count = 400
    plan = mechanism.plan(fleet_size=expected_count)
    assert isinstance(plan, RoundPlan)
    aggregator = mechanism.aggregator({"w": torch.zeros(5)}, plan.stats())
    # the sum's and the count's noise together cost what z alone does (Andrew et al., Thm. 1)
    sigma_b = COUNT_NOISE_FRACTION * expected_count
    z_sum = aggregator.noise_stddev / plan.clip_norm
    assert (z_sum**-2 + (2 * sigma_b) ** -2) ** -0.5 == pytest.approx(z)
    for index in range(expected_count):  # every update far above C: C must shrink
        aggregator.add({"w": torch.full((5,), 10.0 + index)}, 1)
    aggregator.result()
    stats = mechanism.spend(aggregator)
    within = stats["dp_within_clip_fraction"]
    assert abs(within) < 4 * sigma_b / expected_count  # no update was within C: only the count's noise
    assert mechanism.clip_norm == pytest.approx(plan.clip_norm * math.exp(-0.2 * (within - 0.5)))
    assert mechanism.clip_norm > plan.clip_norm  # b̄ ≈ 0 < γ = 0.5: C grows
    small = PrivacyMechanism(_settings(noise_multiplier=z, adaptive_clipping=True), [], None).plan(fleet_size=5)
    assert isinstance(small, str) and "adaptive clipping" in small  # too few vehicles for the count's noise


# -- persistence of the generator ----------------------------------------------------------------


def test_the_noise_generator_resumes_where_it_stopped_and_never_replays() -> None:
    settings = _settings()
    first = PrivacyMechanism(settings, [], None)
    reference = {"w": torch.zeros(1000)}

    def draw(mechanism: PrivacyMechanism) -> torch.Tensor:
        plan = mechanism.plan(fleet_size=1)
        assert isinstance(plan, RoundPlan)
        aggregator = mechanism.aggregator(reference, plan.stats())
        aggregator.add(reference, 1)
        return aggregator.result()["w"]

    round_1 = draw(first)
    restarted = PrivacyMechanism(settings, [], first.state_json())  # what the commit of round 1 persisted
    round_2, round_2_restarted = draw(first), draw(restarted)
    assert torch.equal(round_2, round_2_restarted)
    assert not torch.equal(round_1, round_2)
    assert not torch.equal(draw(PrivacyMechanism(settings, [], None)), round_1)  # a new federation: fresh entropy


# -- sampling ----------------------------------------------------------------------------------


def test_poisson_sampling_takes_each_vehicle_with_probability_q() -> None:
    ids = [f"v{i:04d}" for i in range(4000)]
    counts = [len(poisson_sample(ids, rate=0.25).client_ids) for _ in range(5)]
    sigma = math.sqrt(4000 * 0.25 * 0.75)
    assert all(abs(count - 1000) < 4 * sigma for count in counts)
    selection = poisson_sample(ids, rate=0.25)
    assert selection.results_wanted == len(selection.client_ids)  # the round waits for every sampled vehicle
    assert len(poisson_sample(ids, rate=1.0).client_ids) == 4000


# -- configuration -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"dp_noise_multiplier": -1.0}, "dp_noise_multiplier"),
        ({"dp_noise_multiplier": 1.0, "dp_clip_norm": 0.0}, "dp_clip_norm"),
        ({"dp_noise_multiplier": 1.0, "dp_delta": 1.0}, "dp_delta"),
        ({"dp_noise_multiplier": 1.0, "strategy": "krum"}, "fedavg or fedprox"),
        ({"dp_noise_multiplier": 1.0, "strategy": "fedavg", "update_kind": "full"}, "update_kind"),
        ({"dp_noise_multiplier": 1.0, "over_selection": 1.3}, "over_selection"),
        ({"dp_noise_multiplier": 1.0, "dp_adaptive_clipping": True, "dp_mode": "distributed"}, "central"),
        ({"dp_target_epsilon": 8.0}, "DP on"),
        ({"dp_noise_multiplier": 1.0, "dp_target_epsilon": 0.0}, "dp_target_epsilon"),
        ({"dp_noise_multiplier": 1.0, "update_encoding": "topk"}, "topk_error_feedback"),
    ],
)
def test_dp_settings_are_validated_with_the_setting_named(overrides: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ServerConfig(insecure=True, **overrides)  # type: ignore[arg-type]


def test_dp_settings_come_from_flags_and_environment() -> None:
    config = load_config(
        ServerConfig,
        environ={"FEDVRU_DP_TARGET_EPSILON": "8"},
        flag_values={"insecure": True, "dp_noise_multiplier": "1.1", "dp_clip_norm": "0.5", "dp_mode": "distributed"},
    )
    assert (config.dp_noise_multiplier, config.dp_clip_norm, config.dp_target_epsilon, config.dp_mode) == (
        1.1, 0.5, 8.0, "distributed"
    )
    with pytest.raises(ConfigError, match="dp_mode"):
        load_config(ServerConfig, environ={}, flag_values={"insecure": True, "dp_mode": "local"})


# -- federations -------------------------------------------------------------------------------


def _vehicles(count: int = 3) -> list[VirtualVehicle]:
    return [
        VirtualVehicle(
            f"vehicle-{i}", GivenWindows(f"walkers-{i}", tuple(walker_windows(8, seed=i)), tuple(walker_windows(4, seed=50 + i))),
            train_seed=i,
        )
        for i in range(count)
    ]


def _config(**overrides: object) -> ServerConfig:
    settings: dict[str, object] = {
        "insecure": True, "metrics_port": 0, "num_rounds": 2, "model_hparams_json": HPARAMS_JSON, "strategy": "fedavg",
        "learning_rate": 5e-3, "batch_size": 8, "min_available_clients": 3, "min_fit_clients": 3, "min_fit_results": 2,
        "round_timeout_s": 600.0, "eval_timeout_s": 600.0, "eval_every": 0, "seed": 4,
        "dp_noise_multiplier": 0.5, "dp_clip_norm": 0.5,
    }
    return ServerConfig(**{**settings, **overrides})  # type: ignore[arg-type]


def _run(config: ServerConfig, root: Path) -> tuple[list[dict[str, object]], float | None, str | None]:
    """A federation on ``root`` as ``fedvru server`` runs it: history, the epsilon gauge and why it finished early."""
    server_config = ServerConfig(**{**config.__dict__, "state_dir": root / "server"})
    telemetry = ServerTelemetry()
    service = create_service(server_config, telemetry, initial_model_state(server_config))
    driver = RoundDriver(service)
    fleet = InMemoryFleet(service, _vehicles(), root / "vehicles", workers=1)
    fleet.start()
    try:
        driver.run(threading.Event())
    finally:
        fleet.stop()
        history = service.history()
        service.store.close()
    return history, telemetry.registry.get_sample_value("fedvru_privacy_epsilon"), service.finish_reason


def test_spent_epsilon_survives_a_restart_on_the_same_state_dir(tmp_path: Path) -> None:
    first, gauge, _ = _run(_config(num_rounds=1), tmp_path)
    one_round = epsilon_spent([RoundPrivacy(1.0, 0.5)], 1e-5)
    assert [entry["epsilon"] for entry in first] == [one_round] and gauge == one_round
    again, gauge, _ = _run(_config(num_rounds=2), tmp_path)  # the server stopped; a new one on the same folder
    two_rounds = epsilon_spent([RoundPrivacy(1.0, 0.5)] * 2, 1e-5)
    assert [entry["epsilon"] for entry in again] == [one_round, two_rounds]
    assert gauge == two_rounds


def test_the_budget_finishes_the_federation_and_says_why(tmp_path: Path) -> None:
    one_round = epsilon_spent([RoundPrivacy(1.0, 0.5)], 1e-5)
    target = (one_round + epsilon_spent([RoundPrivacy(1.0, 0.5)] * 2, 1e-5)) / 2
    history, gauge, why = _run(_config(num_rounds=5, dp_target_epsilon=target), tmp_path)
    assert len(history) == 1 and history[0]["epsilon"] == one_round <= target
    assert why is not None and "privacy budget is spent" in why and "dp_target_epsilon" in why
    assert gauge == one_round


def test_dp_off_runs_none_of_the_privacy_code(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With dp_noise_multiplier 0 the driver builds no mechanism and samples as before (the models are today's, bit
    for bit: a fixed-seed run's final hash was compared before and after this module landed)."""

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("DP code ran with DP off")

    monkeypatch.setattr(driver_module, "PrivacyMechanism", refuse)
    monkeypatch.setattr(driver_module, "poisson_sample", refuse)
    config = _config(dp_noise_multiplier=0.0, num_rounds=2, min_fit_results=3)
    first = run_in_memory(config, _vehicles(), state_dir=tmp_path / "a")
    again = run_in_memory(config, _vehicles(), state_dir=tmp_path / "b")
    assert [entry["epsilon"] for entry in first.history] == [None, None]
    assert first.final_model.sha256 == again.final_model.sha256


def test_the_dashboard_shows_the_epsilon_gauge_the_server_exports() -> None:
    board = json.loads((Path(__file__).resolve().parent.parent / "deploy" / "grafana" / "dashboards" / "fedvru.json").read_text())
    expressions = [target["expr"] for panel in board["panels"] for target in panel.get("targets", [])]
    assert "fedvru_privacy_epsilon" in expressions
    telemetry = ServerTelemetry()
    assert telemetry.registry.get_sample_value("fedvru_privacy_epsilon") == 0.0


def test_a_restarted_server_resumes_the_open_dp_round_with_its_plan(tmp_path: Path) -> None:
    """A server killed with a DP round open rebuilds its aggregator from the plan in the store, not from today's fleet."""
    config = ServerConfig(**{**_config(dp_noise_multiplier=1.0, dp_clip_norm=0.3).__dict__, "state_dir": tmp_path / "server"})
    service = create_service(config, ServerTelemetry(), initial_model_state(config))
    driver = RoundDriver(service)
    for index in range(3):
        service.register(ClientRecord(f"vehicle-{index}", 10, 5, "walkers", (tensor_pb2.ENCODING_RAW,)))
    driver._start_fit(threading.Event())
    assert service.open is not None
    opened = service.open.record
    service.store.close()  # the process dies here
    restarted = create_service(config, ServerTelemetry(), initial_model_state(config))
    RoundDriver(restarted)
    phase = restarted.open
    assert phase is not None and (phase.record.round, phase.record.attempt) == (opened.round, opened.attempt)
    assert isinstance(phase.aggregator, DpAggregator)
    assert phase.aggregator.expected_count == 3.0 and phase.aggregator.clip_norm == 0.3
    assert phase.settings.dp_clip_norm == 0.3 and phase.settings.dp_noise_stddev == 0.0  # central: the server adds it
    restarted.store.close()


def test_distributed_mode_refuses_a_norm_check_that_honest_noised_updates_would_fail(tmp_path: Path) -> None:
    settings = dict(insecure=True, dp_noise_multiplier=2.0, dp_clip_norm=1.0, dp_mode="distributed", min_fit_results=1)
    tight = ServerConfig(state_dir=tmp_path / "tight", max_update_l2_norm=100.0, **settings)
    with pytest.raises(ConfigError, match=r"max_update_l2_norm 100.*at least 4\d\d"):
        create_service(tight, ServerTelemetry(), initial_model_state(tight))
    roomy = ServerConfig(state_dir=tmp_path / "roomy", **settings)  # the default 1000 holds the 50,402-parameter model
    create_service(roomy, ServerTelemetry(), initial_model_state(roomy)).store.close()
    # the bound holds for real noised updates of that size
    model = initial_model_state(roomy)
    delta = {name: torch.full_like(t, 1.0) for name, t in model.items() if t.is_floating_point()}
    count = sum(t.numel() for t in delta.values())
    mechanism = privacy_settings(roomy)
    assert mechanism is not None
    bound = distributed_update_norm_bound(mechanism, count)
    norms = [l2_norm(private_update(delta, 1.0, 2.0)) for _ in range(20)]
    assert max(norms) < bound and min(norms) > 0.9 * (bound - 1 - 2.0 * 6.5)
