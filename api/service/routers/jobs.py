"""``/v1/pose-jobs``: pose builds of drives under the data root, run in the background, kept across restarts."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, Response

from api.service.io.schemas import (
    OVERLOADED,
    RETRY_AFTER,
    ErrorOut,
    JobProgress,
    PoseJobOut,
    PoseJobRequest,
    PoseJobsOut,
    utc,
)
from api.service.jobs.store import Job, job_params
from api.service.pose_lookup import resolve_under_root
from api.service.state import ServiceState, State
from api.service.traffic.admission import request_timeout
from geoservice.poses.cache import settings_difference
from geoservice.poses.plan import plan_drive

router = APIRouter(prefix="/v1/pose-jobs", tags=["pose jobs"])

JobId = Annotated[str, Path(min_length=1, max_length=64, pattern=r"^[0-9a-f]+$", description="the job's id")]


def job_out(j: Job, state: ServiceState) -> PoseJobOut:
    result = j.result
    if result is not None:
        result = result | {"failures": [state.redact(f) for f in result.get("failures", [])]}
    return PoseJobOut(id=j.id, state=j.state, drive=j.drive, path=j.drive_path, request=j.request,
                      progress=JobProgress(done=j.done, total=j.total, fraction=round(j.done / j.total, 4)
                                           if j.total else 0.0),
                      result=result, error=state.redact(j.error), note=j.note, interruptions=j.interruptions,
                      created=utc(j.created), started=utc(j.started), finished=utc(j.finished))


def _enabled(state: ServiceState) -> None:
    if state.jobs is None:
        raise HTTPException(503, "pose jobs are off on this server: they need LIDARTOUCH_DATA_ROOT and "
                                 "LIDARTOUCH_POSE_CACHE")


def _submit(state: ServiceState, req: PoseJobRequest) -> Job:
    drive, rel = resolve_under_root(state.settings.data_root, req.drive)
    request = req.model_dump()
    params = job_params(request)
    recorded = state.poses.params()
    difference = None if recorded is None else settings_difference(recorded, params.to_dict())
    if difference:
        raise HTTPException(409, f"the pose cache was built with other settings ({difference})")
    plan = plan_drive(drive, params)
    if not plan.requested:
        raise HTTPException(422, f"{drive.name} has no frame whose sources {list(req.offsets)} all exist")
    return state.jobs.create(request, drive.name, rel, len(plan.requested))


@router.post("", status_code=202, response_model=PoseJobOut, summary="start a pose build of a drive",
             dependencies=[Depends(request_timeout)],
             responses={404: {"model": ErrorOut, "description": "no such drive under the data root"},
                        409: {"model": ErrorOut, "description": "the pose cache holds other settings"},
                        422: {"model": ErrorOut, "description": "invalid request or a path outside the data root"},
                        503: {"model": ErrorOut, "description": f"pose jobs are off on this server; or {OVERLOADED}",
                              "headers": RETRY_AFTER}})
async def create_job(request: Request, req: PoseJobRequest, response: Response, state: State) -> PoseJobOut:
    _enabled(state)
    job = await state.compute(request, "jobs", _submit, state, req)
    state.runner.wake()
    response.headers["Location"] = f"/v1/pose-jobs/{job.id}"
    return job_out(job, state)


@router.get("/{job_id}", response_model=PoseJobOut, summary="state, progress and counts of a pose job",
            responses={404: {"model": ErrorOut, "description": "no such job"},
                       503: {"model": ErrorOut, "description": "pose jobs are off on this server"}})
def get_job(job_id: JobId, state: State) -> PoseJobOut:
    _enabled(state)
    job = state.jobs.get(job_id)
    if job is None:
        raise HTTPException(404, f"no pose job {job_id}")
    return job_out(job, state)


@router.get("", response_model=PoseJobsOut, summary="the latest pose jobs, newest first",
            responses={503: {"model": ErrorOut, "description": "pose jobs are off on this server"}})
def list_jobs(state: State, limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> PoseJobsOut:
    _enabled(state)
    return PoseJobsOut(jobs=[job_out(j, state) for j in state.jobs.list(limit)])
