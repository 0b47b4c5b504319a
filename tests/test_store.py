"""The durable store's update journal: reusable slot files, restarts, and the schema version."""

from __future__ import annotations

import sqlite3
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch

from fedvru.server.slots import SlotFiles
from fedvru.server.store import (
    KEEP_MODEL_FILES,
    PHASE_DONE,
    PHASE_FIT,
    AcceptedUpdate,
    ClientRecord,
    RoundRecord,
    StateStore,
    TaskRecord,
)


def test_slots_are_reused_after_release_and_keep_the_recorded_length(tmp_path: Path) -> None:
    slots = SlotFiles(tmp_path)
    first, second = slots.take(), slots.take()
    assert first != second
    slots.write(first, b"a long first payload")
    slots.release([first])
    assert slots.take() == first  # reused, not a new file
    slots.write(first, b"short")
    assert slots.read(first, 5) == b"short"
    with pytest.raises(OSError, match=r"slot-000000\.bin holds 20 bytes, its database row records 21"):
        slots.read(first, 21)


def test_slots_in_use_are_not_handed_out_after_a_reopen(tmp_path: Path) -> None:
    slots = SlotFiles(tmp_path)
    for slot in (slots.take(), slots.take(), slots.take()):
        slots.write(slot, b"x")
    reopened = SlotFiles(tmp_path, in_use=[0, 2])
    assert reopened.take() == 1
    assert reopened.take() == 3  # 0 and 2 still hold journaled payloads


def _open_fit_round(store: StateStore, round_number: int, num_tasks: int) -> tuple[RoundRecord, list[TaskRecord]]:
    now = time.time()
    record = RoundRecord(round_number, 1, PHASE_FIT, round_number - 1, num_tasks, now + 60, now, None, {})
    tasks = [TaskRecord(f"r{round_number}t{i}", round_number, 1, "fit", f"c{i}", round_number - 1) for i in range(num_tasks)]
    store.open_round(record, tasks)
    return record, tasks


def _journal(store: StateStore, task: TaskRecord, payload: bytes) -> None:
    store.journal_update(task, AcceptedUpdate(task.task_id, task.client_id, 10, 0.5, len(payload)), payload)


def test_journaled_payloads_survive_a_restart_and_closed_rounds_free_their_slots(tmp_path: Path) -> None:
    store = StateStore(tmp_path)
    store.initialize("lstm-ed", "{}", {"w": torch.zeros(3)})
    record, tasks = _open_fit_round(store, 1, 3)
    payloads = {task.task_id: bytes([index]) * (1000 - index) for index, task in enumerate(tasks)}
    for task in tasks[:2]:
        _journal(store, task, payloads[task.task_id])
    store.close()

    restarted = StateStore(tmp_path)  # as after kill -9: the open round's slots are busy
    assert [u.task_id for u in restarted.accepted_updates(1, 1)] == [t.task_id for t in tasks[:2]]
    for task in tasks[:2]:
        assert restarted.update_payload(task.task_id) == payloads[task.task_id]
    _journal(restarted, tasks[2], payloads[tasks[2].task_id])
    assert restarted.update_payload(tasks[2].task_id) == payloads[tasks[2].task_id]
    slot_files = sorted(p.name for p in (tmp_path / "updates").iterdir())
    assert len(slot_files) == 3

    restarted.close_round(record, PHASE_DONE)
    restarted.release_update_slots(record)
    _, next_tasks = _open_fit_round(restarted, 2, 3)
    for task in next_tasks:
        _journal(restarted, task, b"next round")
    assert sorted(p.name for p in (tmp_path / "updates").iterdir()) == slot_files  # reused, none added
    assert all(restarted.update_payload(task.task_id) == b"next round" for task in next_tasks)


def test_a_state_folder_of_another_schema_version_is_refused(tmp_path: Path) -> None:
    with sqlite3.connect(tmp_path / "federation.sqlite3") as db:  # a folder from before schema versions
        db.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
    with pytest.raises(RuntimeError, match="has schema version 0; this fedvru reads version 2"):
        StateStore(tmp_path)


def test_model_versions_live_in_a_ring_of_files_and_the_latest_survives_a_restart(tmp_path: Path) -> None:
    store = StateStore(tmp_path)
    store.initialize("lstm-ed", "{}", {"w": torch.zeros(3)})
    for round_number in range(1, KEEP_MODEL_FILES + 3):
        record, _ = _open_fit_round(store, round_number, 1)
        state = {"w": torch.full((3,), float(round_number)), "b": torch.arange(20 - round_number, dtype=torch.float32)}
        momentum = {"w": torch.full((3,), -float(round_number), dtype=torch.float64)}
        snapshot, payload = store.commit_round(record, state, momentum, PHASE_DONE)
        assert store.model_file_bytes(snapshot.version) == payload
    store.close()

    assert len(list((tmp_path / "models").glob("model-*.bin"))) == KEEP_MODEL_FILES
    restarted = StateStore(tmp_path)
    latest = restarted.latest_model()
    assert latest.version == KEEP_MODEL_FILES + 2
    # its file held a longer payload before, which the recorded length cuts off
    assert torch.equal(latest.state["b"], torch.arange(20 - latest.version, dtype=torch.float32))
    assert torch.equal(restarted.strategy_state(latest.version)["w"], torch.full((3,), -float(latest.version), dtype=torch.float64))
    assert restarted.strategy_state(0) == {}
    with pytest.raises(RuntimeError, match="model version 2 was overwritten"):
        restarted.model_file_bytes(2)


def test_registrations_and_journal_rows_committed_together_are_all_durable(tmp_path: Path) -> None:
    store = StateStore(tmp_path)
    _, tasks = _open_fit_round(store, 1, 20)
    vehicles = [ClientRecord(f"v{i}", i + 1, 0, "d", (1,)) for i in range(60)]
    with ThreadPoolExecutor(8) as pool:  # rows queue up behind each other's commits and share them
        futures = [pool.submit(store.save_client, vehicle) for vehicle in vehicles]
        futures += [pool.submit(_journal, store, task, task.task_id.encode()) for task in tasks]
        for future in futures:
            future.result()
    store.close()
    restarted = StateStore(tmp_path)
    assert restarted.clients() == {vehicle.client_id: vehicle for vehicle in vehicles}
    assert sorted(u.task_id for u in restarted.accepted_updates(1, 1)) == sorted(t.task_id for t in tasks)
    assert all(restarted.update_payload(t.task_id) == t.task_id.encode() for t in tasks)
