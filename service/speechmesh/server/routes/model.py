"""The model area of the REST API: ``GET /v1/model`` (the loaded model's card) and ``GET /v1/styles``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse

from ...pipeline import BACKENDS
from ..common import resolve_backend
from ..deps import API_KEY, PoolDep, SettingsDep
from ..problems import ModelUnavailableError, problem_doc

COMMON_RESPONSES = {401: problem_doc("an API key is required"), 422: problem_doc("a field has the wrong type")}

router = APIRouter(tags=["model"], dependencies=API_KEY)


@router.get("/v1/model", summary="The model card", responses={
    200: {"content": {"application/json": {"example": {"format": "speechmesh-model/1", "id": "speechmesh-default-v1",
                                                       "fps": 25.0, "output_space": "weights",
                                                       "styles": ["calm", "lively"]}}}},
    503: problem_doc("no model is loaded (backend procedural only)"), 401: COMMON_RESPONSES[401]})  # fmt: skip
async def model_card(pool: PoolDep) -> JSONResponse:
    """id, fps, styles, output space and basis names, training and metrics of the loaded model."""
    if not pool.pipeline.has_model:
        raise ModelUnavailableError("no model is loaded; this server animates with backend 'procedural' only "
                                    "(GET /v1/styles?backend=procedural).")  # fmt: skip
    from fastapi.encoders import jsonable_encoder  # loads pydantic.v1 (0.15 s): not on the start-up path

    return JSONResponse(jsonable_encoder(pool.pipeline.predictor.card.to_json()))


@router.get("/v1/styles", summary="Speaking styles", responses={
    200: {"content": {"application/json": {"example": {"backend": "model", "styles": ["calm", "lively"],
                                                       "default": "the even mix of all styles",
                                                       "mix_example": {"calm": 0.5, "lively": 0.5}}}}},
    **COMMON_RESPONSES, 400: problem_doc("unknown backend"), 503: problem_doc("no model is loaded")})  # fmt: skip
async def styles(
    pool: PoolDep,
    settings: SettingsDep,
    backend: str | None = Query(
        None,
        description="model or procedural; default: the server's",
        json_schema_extra={"enum": list(BACKENDS)},
        examples=["procedural"],
    ),  # fmt: skip
) -> dict[str, Any]:
    """The style names the `style` field takes, for a backend."""
    name = resolve_backend(backend, settings.backend, pool.pipeline.has_model)
    names = pool.pipeline.styles(name)  # type: ignore[arg-type]
    default = "the even mix of all styles" if name == "model" else "neutral"
    mix = {n: round(1.0 / min(2, len(names)), 6) for n in names[:2]}
    return {"backend": name, "styles": names, "default": default, "mix_example": mix}
