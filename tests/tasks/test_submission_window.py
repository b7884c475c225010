"""The generate flow's submission window (issue 24): a bounded number of chunks in flight
on a real Dask cluster, handed out in the order given, retries first."""

import time

import pytest
from distributed import Client, LocalCluster

from tasks.prefect_tasks import IN_FLIGHT_PER_WORKER, MIN_IN_FLIGHT, _SubmissionWindow


def _work(chunk: int) -> int:
    time.sleep(0.002)
    return chunk


class _Recorder:
    """What the window needs of the chunk dispatch: the client and a submit, here of a tiny task."""

    def __init__(self, client: Client):
        self.client, self.window = client, None
        self.submitted: list[int] = []
        self.in_flight_at_submit: list[int] = []

    def submit(self, chunk: int):
        if self.window is not None:
            self.in_flight_at_submit.append(self.window.finished.count())
        self.submitted.append(chunk)
        return self.client.submit(_work, chunk, key=f"work-{chunk}-{len(self.submitted)}", pure=False)


@pytest.fixture(scope="module")
def client():
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        with Client(cluster) as client:
            yield client


def test_the_window_bounds_what_is_in_flight_and_keeps_the_order(client):
    recorder = _Recorder(client)
    chunks = list(range(60))
    window = _SubmissionWindow(recorder, chunks)
    recorder.window = window
    limit = max(MIN_IN_FLIGHT, IN_FLIGHT_PER_WORKER * 1)
    assert len(recorder.submitted) == limit  # the first window, nothing more
    finished = []
    for batch in window.batches():
        finished += [future.result() for future in batch]
        window.refill()
    assert sorted(finished) == chunks and recorder.submitted == chunks
    assert max(recorder.in_flight_at_submit) < limit  # a submit always found room in the window


def test_a_retried_chunk_goes_before_the_rest(client):
    recorder = _Recorder(client)
    window = _SubmissionWindow(recorder, list(range(30)))
    first = next(window.batches())
    retried = first[0].result()
    window.resubmit(retried)
    window.refill()
    assert retried in recorder.submitted[MIN_IN_FLIGHT:][: len(first)]
    for _ in window.batches():
        window.refill()
    assert recorder.submitted.count(retried) == 2 and sorted(set(recorder.submitted)) == list(range(30))


def test_cancel_drops_what_was_never_submitted(client):
    recorder = _Recorder(client)
    window = _SubmissionWindow(recorder, list(range(100)))
    window.cancel()
    drained = [future for batch in window.batches() for future in batch]
    assert len(recorder.submitted) == MIN_IN_FLIGHT  # nothing handed out after the cancel
    assert len(drained) == MIN_IN_FLIGHT and all(future.status in ("cancelled", "finished") for future in drained)
