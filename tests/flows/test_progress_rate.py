"""The generate flow's progress artifact is updated at a bounded rate (issue 24): however
fast chunks finish, at most one update per PROGRESS_INTERVAL, and the last count once at
the end; the listeners still hear of every chunk."""

import uuid

import pytest

from flows import generate as generate_module
from flows.generate import _ChunkProgress, listening
from storage.store import TrajectoryStore
from tests.flows.conftest import SMALL


def _progress_of(artifact_id) -> float:
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        return float(client.read_artifacts(artifact_filter=_by_id(artifact_id))[0].data)


def _by_id(artifact_id):
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterId

    return ArtifactFilter(id=ArtifactFilterId(any_=[artifact_id]))


def test_progress_updates_are_rate_bounded_and_the_last_one_lands(prefect_server, tmp_path, monkeypatch):
    from optimal_control.campaign import CampaignSpec

    store = TrajectoryStore.create(str(tmp_path / "p.zarr"), CampaignSpec(**SMALL), chunk_size=1)
    monkeypatch.setattr(generate_module, "PROGRESS_KEY", f"progress-{uuid.uuid4().hex[:8]}")
    monkeypatch.setattr(generate_module, "PROGRESS_INTERVAL", 3600.0)  # none due before the end
    heard = []
    with listening(lambda event, payload: heard.append(payload["chunk"])):
        progress = _ChunkProgress(store, list(range(store.n_chunks)))
        for chunk in range(store.n_chunks):
            progress([{"chunk": chunk, "ok": True}])
        assert _progress_of(progress.artifact) == pytest.approx(0.0)  # not one update per chunk
        progress.flush()
    assert _progress_of(progress.artifact) == pytest.approx(100.0)
    assert heard == list(range(store.n_chunks))


def test_an_update_is_due_once_the_interval_passed(prefect_server, tmp_path, monkeypatch):
    from optimal_control.campaign import CampaignSpec

    store = TrajectoryStore.create(str(tmp_path / "q.zarr"), CampaignSpec(**SMALL), chunk_size=6)
    monkeypatch.setattr(generate_module, "PROGRESS_INTERVAL", 0.0)
    progress = _ChunkProgress(store, list(range(store.n_chunks)))
    progress([{"chunk": 0, "ok": True}])
    assert _progress_of(progress.artifact) == pytest.approx(100.0 / store.n_chunks)
