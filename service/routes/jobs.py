"""Jobs: poll status, progress and result; cancel."""

from __future__ import annotations

from fastapi import APIRouter, Path

from ..deps import Planning, Tenant
from ..problems import ProblemError, StrictRoute, problem_responses
from ..schemas import JobStatus

router = APIRouter(route_class=StrictRoute, prefix="/v1/jobs", tags=["jobs"])

JobId = Path(max_length=64, pattern=r"^[0-9a-f]+$")


def _job(planning: Planning, job_id: str, tenant: str) -> JobStatus:
    job = planning.store.get_job(job_id)
    if job is None or job["tenant"] != tenant:  # another tenant's job does not exist for this one
        raise ProblemError(404, "not-found", "Not found", f"no job {job_id!r}")
    return planning.job_status(job)


@router.get("/{job_id}", response_model=JobStatus, status_code=200, responses=problem_responses(401, 404))
async def get_job(planning: Planning, tenant: Tenant, job_id: str = JobId) -> JobStatus:
    """A job's status, progress and (once succeeded) result."""
    return _job(planning, job_id, tenant)


@router.delete("/{job_id}", response_model=JobStatus, status_code=202, responses=problem_responses(401, 404, 409))
async def cancel_job(planning: Planning, tenant: Tenant, job_id: str = JobId) -> JobStatus:
    """Cancel a queued or running job (a running one stops at its next progress report)."""
    _job(planning, job_id, tenant)
    status = planning.store.request_cancel(job_id)
    if status is None:
        raise ProblemError(404, "not-found", "Not found", f"no job {job_id!r}")
    if status not in ("queued", "running", "cancelled"):
        raise ProblemError(409, "job-finished", "Job already finished", f"the job is {status}")
    return _job(planning, job_id, tenant)
