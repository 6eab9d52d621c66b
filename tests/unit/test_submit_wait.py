"""`lift3d submit`'s waiting when the job's log stream breaks (a dashboard restart, a proxy that
closes the websocket): it goes on polling the job's status. A stand-in for the Jobs client, since a
broken websocket cannot be made on demand with a real cluster; the streaming itself is tested on
a real `ray start --head` in tests/integration/test_submit.py."""

from ray.job_submission import JobStatus

from pipeline import submit


class BrokenStreamClient:
    def __init__(self, statuses):
        self.statuses = list(statuses)

    async def tail_job_logs(self, job_id):
        yield "lifting 3/10\n"
        raise RuntimeError("Connection closed unexpectedly")

    def get_job_status(self, job_id):
        return self.statuses.pop(0) if len(self.statuses) > 1 else self.statuses[0]


def test_a_broken_log_stream_falls_back_to_the_status(monkeypatch):
    monkeypatch.setattr(submit, "POLL_S", 0.01)
    lines = []
    client = BrokenStreamClient([JobStatus.RUNNING, JobStatus.RUNNING, JobStatus.SUCCEEDED])
    assert submit.wait_for_job(client, "raysubmit_1", "follow it", None, lines.append) == "SUCCEEDED"
    assert lines[0] == "lifting 3/10"
    assert lines[1].startswith("(the job's log stream ended: RuntimeError: Connection closed unexpectedly")


def test_the_timeout_holds_after_a_broken_stream(monkeypatch):
    monkeypatch.setattr(submit, "POLL_S", 0.01)
    lines = []
    client = BrokenStreamClient([JobStatus.RUNNING])
    assert submit.wait_for_job(client, "raysubmit_1", "follow it with X", 0.2, lines.append) == "RUNNING"
    assert lines[-1] == "still RUNNING after 0s; follow it with X"
