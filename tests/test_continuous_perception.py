"""A vehicle that keeps perceiving: its camera runs for the life of the client, trajectories go into
its on-disk store, and each round trains on what it has seen so far."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from test_emulated_source import corridor_rows

from fedvru.common.data.windows import SceneWindow
from fedvru.perception.calibration import load_calibration
from fedvru.perception.chain import PerceptionConfig
from fedvru.perception.emulation import EmulatorConfig
from fedvru.perception.inputs import PerceptionInput
from fedvru.perception.providers import ContinuousPerceptionProvider
from fedvru.perception.sources import EmulatedSource, SourceFrame, emulated_world_source
from fedvru.perception.store import StoreLimits, TrajectoryStore
from fedvru.server.config import ServerConfig
from fedvru.server.memory_fleet import VirtualVehicle, run_in_memory

pytestmark = pytest.mark.timeout(300)

EXACT = EmulatorConfig(position_noise_px=0.0, size_noise_frac=0.0, miss_probability=0.0, false_positives_per_frame=0.0)
TOP_DOWN = load_calibration(None, 0.02)
REPEAT_FRAMES = 400  # one pass of the four walkers: 16 s of a 25 frames/s camera
LIMITS = StoreLimits(max_age_s=3600.0, max_bytes=1 << 24)


class GatedCamera:
    """A camera that shows the first ``open_frames`` frames, then nothing until ``gate`` is set, then the rest:
    a vehicle that saw some walkers before round 1 and more before round 2."""

    live, frame_count = True, None

    def __init__(self, recording: EmulatedSource, open_frames: int) -> None:
        self._recording = recording
        self._open_frames = open_frames
        self.gate = threading.Event()
        self.waiting = threading.Event()

    @property
    def name(self) -> str:
        return self._recording.name

    @property
    def fps(self) -> float | None:
        return self._recording.fps

    def frames(self) -> Iterator[SourceFrame]:
        for index, item in enumerate(self._recording.frames()):
            if index == self._open_frames:
                self.waiting.set()
                self.gate.wait()
            yield item


def corridor_camera(repeats: int, open_frames: int) -> tuple[GatedCamera, PerceptionInput]:
    source, calibration = emulated_world_source(corridor_rows(repeats), TOP_DOWN.world_from_image, "corridor", config=EXACT)
    camera = GatedCamera(source, open_frames)
    return camera, PerceptionInput(camera, None, calibration)


def after_passes(passes: int) -> int:
    """Frames until the walkers of ``passes`` passes have been out of view long enough (60 > 40 frames) to have ended."""
    return passes * REPEAT_FRAMES + 60


def stored_trajectories(provider: ContinuousPerceptionProvider) -> int:
    return sum(len(np.unique(recording.rows[:, 1])) for recording in provider.store.recordings()[1])


def wait_for(condition: Callable[[], bool], timeout_s: float = 60.0) -> None:
    deadline_s = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline_s, "timed out"
        time.sleep(0.05)


def examples(windows: list[SceneWindow]) -> int:
    return sum(window.num_agents for window in windows)


def test_each_round_trains_on_what_the_vehicle_has_seen_so_far(tmp_path: Path) -> None:
    camera, perceived = corridor_camera(repeats=6, open_frames=after_passes(3))
    provider = ContinuousPerceptionProvider(perceived, PerceptionConfig(), TrajectoryStore(tmp_path / "store", LIMITS))
    seen_before_round_2: list[int] = []

    def between_rounds(round_number: int, _model: object) -> None:
        if round_number == 1:
            camera.gate.set()  # the vehicle drives on and sees three more passes
            assert provider.wait(timeout_s=120)
            seen_before_round_2.append(examples(provider.train_windows()))

    server = ServerConfig(
        insecure=True, metrics_port=0, num_rounds=2, model_hparams_json='{"hidden_dim": 16, "embedding_dim": 8}',
        strategy="fedavg", batch_size=8, min_available_clients=1, min_fit_clients=1, min_fit_results=1,
        min_evaluate_clients=1, round_timeout_s=600.0, eval_timeout_s=600.0, eval_every=1, seed=4,
    )
    with provider:
        wait_for(lambda: camera.waiting.is_set() and stored_trajectories(provider) == 12)  # 3 passes × 4 walkers
        seen_in_round_1 = examples(provider.train_windows())
        vehicles = [VirtualVehicle("vehicle-0", provider)]
        run = run_in_memory(server, vehicles, state_dir=tmp_path / "fleet", on_commit=between_rounds)
    assert provider.error is None and stored_trajectories(provider) == 24
    first, second = run.history
    assert first["completed"] == second["completed"] == 1 and first["evaluated"] == second["evaluated"] == 1
    assert first["num_examples"] == seen_in_round_1 > 0
    assert second["num_examples"] == seen_before_round_2[0] > seen_in_round_1


def test_the_store_keeps_what_was_seen_across_a_restart(tmp_path: Path) -> None:
    _, perceived = corridor_camera(repeats=2, open_frames=after_passes(2))  # never reached: a recording that ends
    before = ContinuousPerceptionProvider(perceived, PerceptionConfig(), TrajectoryStore(tmp_path, LIMITS))
    with before:
        assert before.wait(timeout_s=120)
    seen = examples(before.train_windows())
    _, again = corridor_camera(repeats=2, open_frames=after_passes(2))
    after = ContinuousPerceptionProvider(again, PerceptionConfig(), TrajectoryStore(tmp_path, LIMITS))
    assert examples(after.train_windows()) == seen > 0  # before its camera starts
    with after:
        assert after.wait(timeout_s=120)
    _, recordings = after.store.recordings()
    assert len(recordings) == 2 and len({recording.scene for recording in recordings}) == 2  # one scene per run
    assert examples(after.train_windows()) == 2 * seen


def test_closing_a_camera_stores_the_tracks_it_still_sees(tmp_path: Path) -> None:
    # the vehicle is shut down while the second pass's walkers are in view, halfway through it
    camera, perceived = corridor_camera(repeats=2, open_frames=REPEAT_FRAMES + REPEAT_FRAMES // 2)
    provider = ContinuousPerceptionProvider(perceived, PerceptionConfig(), TrajectoryStore(tmp_path, LIMITS))
    with provider:
        wait_for(camera.waiting.is_set)
        wait_for(lambda: stored_trajectories(provider) == 4)
        camera.gate.set()
    assert stored_trajectories(provider) == 8 and not provider.perceiving


class FailingCamera(GatedCamera):
    """A camera that is unplugged where the gate would be."""

    def frames(self) -> Iterator[SourceFrame]:
        for index, item in enumerate(self._recording.frames()):
            if index == self._open_frames:
                raise OSError("camera unplugged")
            yield item


def test_a_failing_camera_ends_perception_not_the_vehicle(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    source, calibration = emulated_world_source(corridor_rows(2), TOP_DOWN.world_from_image, "corridor", config=EXACT)
    camera = FailingCamera(source, after_passes(1))
    perceived = PerceptionInput(camera, None, calibration)
    provider = ContinuousPerceptionProvider(perceived, PerceptionConfig(), TrajectoryStore(tmp_path, LIMITS))
    with caplog.at_level(logging.ERROR), provider:
        assert provider.wait(timeout_s=120)
    assert isinstance(provider.error, OSError) and "raised in the read stage of the perception chain" in caplog.text
    assert stored_trajectories(provider) == 4 and examples(provider.train_windows()) > 0  # what it saw before
