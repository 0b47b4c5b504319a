"""One round driver, two fleets: virtual vehicles in memory and real vehicle agents over gRPC."""

from __future__ import annotations

import random
import threading
from pathlib import Path

import pytest
import torch

from fedvru.client.agent import CLIENT_ID_FILE, VehicleAgent
from fedvru.client.config import ClientConfig
from fedvru.client.connection import Backoff, FederationConnection
from fedvru.common.data.datasets import GivenWindows
from fedvru.common.files import atomic_write
from fedvru.common.models.registry import build_model
from fedvru.common.training.local import evaluate
from fedvru.server.config import ServerConfig
from fedvru.server.memory_fleet import VirtualVehicle, run_in_memory
from fedvru.server.trajectory_benchmark import best_round
from conftest import walker_windows

pytestmark = pytest.mark.timeout(300)

HPARAMS_JSON = '{"hidden_dim": 16, "embedding_dim": 8}'


def _vehicles(count: int = 3, train_windows: int = 24) -> list[VirtualVehicle]:
    return [
        VirtualVehicle(
            f"vehicle-{i}",
            GivenWindows(f"walkers-{i}", tuple(walker_windows(train_windows, seed=i)), tuple(walker_windows(8, seed=100 + i))),
            train_seed=i,
        )
        for i in range(count)
    ]


def _config(**overrides: object) -> ServerConfig:
    everyone = overrides.pop("everyone", 3)
    settings: dict[str, object] = {
        "insecure": True, "metrics_port": 0, "num_rounds": 3, "model_hparams_json": HPARAMS_JSON, "strategy": "fedavg",
        "learning_rate": 5e-3, "batch_size": 8, "min_available_clients": everyone, "min_fit_clients": everyone,
        "min_fit_results": everyone, "min_evaluate_clients": everyone, "round_timeout_s": 600.0, "eval_timeout_s": 600.0,
        "eval_every": 1, "seed": 4,
    }
    return ServerConfig(**{**settings, **overrides})


def test_in_memory_federation_learns_and_is_reproducible(tmp_path: Path) -> None:
    vehicles = _vehicles(train_windows=12)
    first = run_in_memory(_config(num_rounds=2), vehicles, state_dir=tmp_path / "a")
    again = run_in_memory(_config(num_rounds=2), vehicles, state_dir=tmp_path / "b")
    assert [entry["round"] for entry in first.history] == [1, 2]
    assert all(entry["completed"] == 3 and entry["evaluated"] == 3 for entry in first.history)
    assert first.history[-1]["ade"] < first.history[0]["ade"]
    assert first.final_model.sha256 == again.final_model.sha256  # same seed, same models, bit for bit
    assert {"dispatch", "first_result", "last_result", "close", "aggregate", "commit", "publish"} <= set(first.history[0]["phases"])


def test_the_same_driver_over_grpc_gives_the_same_models(tmp_path: Path, make_server) -> None:
    vehicles = _vehicles()
    in_memory = run_in_memory(_config(num_rounds=2, eval_every=0), vehicles, state_dir=tmp_path / "memory")
    settings = {k: v for k, v in _config(num_rounds=2, eval_every=0).__dict__.items() if k not in ("state_dir", "listen_address")}
    server = make_server(**settings, state_dir=tmp_path / "grpc-server")
    stop = threading.Event()
    agents = []
    for vehicle in vehicles:
        vehicle_dir = tmp_path / "grpc-vehicles" / vehicle.vehicle_id
        vehicle_dir.mkdir(parents=True)
        atomic_write(vehicle_dir / CLIENT_ID_FILE, vehicle.vehicle_id.encode())
        config = ClientConfig(insecure=True, state_dir=vehicle_dir, train_seed=vehicle.train_seed, long_poll_s=2.0,
                              server_address=f"127.0.0.1:{server.port}")
        connection = FederationConnection(
            config.server_address, rpc_timeout_s=30.0, backoff=Backoff(0.1, 1.0, random.Random(0)), stop=stop,
            chunk_bytes=1 << 20,
        )
        agents.append((VehicleAgent(config, vehicle.provider, connection, stop, random.Random(vehicle.vehicle_id)), connection))
    threads = [threading.Thread(target=agent.run) for agent, _ in agents]
    for thread in threads:
        thread.start()
    assert server.wait_finished(240), "the gRPC federation did not finish"
    stop.set()
    for thread in threads:
        thread.join(60)
    for _, connection in agents:
        connection.close()
    over_grpc = server.service.model.state
    for name, tensor in in_memory.final_model.state.items():  # the sum's order of arrival may differ: float rounding only
        assert torch.allclose(tensor, over_grpc[name], atol=1e-6), name


def test_hundreds_of_virtual_vehicles_with_partial_participation(tmp_path: Path) -> None:
    vehicles = _vehicles(count=300, train_windows=2)
    run = run_in_memory(
        _config(everyone=30, min_available_clients=300, fraction_fit=0.1, num_rounds=2, eval_every=0),
        vehicles,
        state_dir=tmp_path,
        workers=2,
    )
    assert [(entry["selected"], entry["completed"]) for entry in run.history] == [(30, 30), (30, 30)]


def test_waiting_virtual_vehicles_stay_connected_without_heartbeats(tmp_path: Path) -> None:
    # offline after 2 x 0.05 s of silence: rounds far longer than that need every vehicle connected throughout
    run = run_in_memory(_config(num_rounds=2, heartbeat_interval_s=0.05), _vehicles(train_windows=12), state_dir=tmp_path)
    assert [(entry["completed"], entry["evaluated"]) for entry in run.history] == [(3, 3), (3, 3)]


def test_best_round_is_the_lowest_federated_ade_and_a_model_can_be_kept(tmp_path: Path) -> None:
    assert best_round([{"round": 1, "ade": None}, {"round": 2, "ade": 0.5}, {"round": 3, "ade": 0.4}]) == 3
    assert best_round([{"round": 1, "ade": 0.4}, {"round": 2, "ade": 0.4}]) == 1
    with pytest.raises(ValueError, match="evaluated"):
        best_round([{"round": 1, "ade": None}])
    kept: dict[int, dict[str, torch.Tensor]] = {}
    run = run_in_memory(_config(), _vehicles(), state_dir=tmp_path,
                        on_commit=lambda number, model: kept.setdefault(number, dict(model.state)))
    assert sorted(kept) == [1, 2, 3]
    best = best_round(run.history)
    model = build_model("lstm-ed", {"hidden_dim": 16, "embedding_dim": 8})
    model.load_state_dict(kept[best])
    windows = [w for vehicle in _vehicles() for w in vehicle.provider.test_windows()]
    entry = next(e for e in run.history if e["round"] == best)
    assert evaluate(model, windows).ade_m == pytest.approx(entry["ade"], rel=1e-5)
