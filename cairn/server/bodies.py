"""Request bodies: JSON only, parsed off the event loop, their schemas put back into OpenAPI.

FastAPI parses and validates a declared body on the event loop: for a batch of
a few megabytes that is a second of CPU during which no other request is
served. Routes with a body take it raw instead and call :func:`read_json`, which
refuses a body that does not say it is JSON (415, so a browser cannot post one
cross-site as ``text/plain``), then parses and validates it on a worker thread.
A body that is not JSON is a 400 saying so, one nested deeper than the parser goes
another 400; a body that does not match the schema is the same 422 problem FastAPI
would give. :func:`document_bodies` adds the models to the OpenAPI components,
where the route's ``openapi_extra`` (:func:`json_body`) refers to them.
"""
from __future__ import annotations

import json
from typing import TypeVar

import anyio
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError
from pydantic.json_schema import models_json_schema

from cairn.server.errors import BodyNotJson, BodyTooDeep, FieldError, UnsupportedMediaType

Model = TypeVar("Model", bound=BaseModel)

JSON_MEDIA_TYPE = "application/json"


def json_body(model: type[BaseModel], required: bool = True) -> dict:
    """``openapi_extra`` of a route whose JSON body is ``model`` (see :func:`document_bodies`)."""
    return {"requestBody": {"required": required, "content": {
        JSON_MEDIA_TYPE: {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}}}}}


def is_json(content_type: str | None) -> bool:
    """``application/json`` or ``application/<anything>+json``, parameters (charset) aside."""
    media = (content_type or "").split(";", 1)[0].strip().lower()
    return media == JSON_MEDIA_TYPE or (media.startswith("application/") and media.endswith("+json"))


def require_json(content_type: str | None) -> None:
    """UnsupportedMediaType (415) naming Content-Type unless it says JSON."""
    if not is_json(content_type):
        got = "none" if content_type is None else repr(content_type[:100])
        raise UnsupportedMediaType(f"a request body must be JSON, sent with Content-Type: {JSON_MEDIA_TYPE}; "
                                   f"got {got}", [FieldError("Content-Type", f"must be {JSON_MEDIA_TYPE}")])


def parse_body(model: type[Model], body: bytes) -> Model:
    """``model`` from a JSON body: BodyNotJson or BodyTooDeep (400), RequestValidationError (422) naming fields."""
    try:
        data = json.loads(body)
    except RecursionError:
        raise BodyTooDeep("the body nests deeper than the JSON parser goes; Cairn's bodies nest a few levels",
                          [FieldError("body", "nested too deeply")]) from None
    except (ValueError, UnicodeDecodeError) as e:
        reason = "empty" if not body.strip() else getattr(e, "msg", None) or str(e)
        where = f" at line {e.lineno} column {e.colno}" if isinstance(e, json.JSONDecodeError) else ""
        raise BodyNotJson(f"body is not JSON: {reason}{where}", [FieldError("body", f"not JSON: {reason}")]) from None
    try:
        return model.model_validate(data)
    except RecursionError:
        raise BodyTooDeep("the body nests too deeply to be validated",
                          [FieldError("body", "nested too deeply")]) from None
    except ValidationError as e:
        raise RequestValidationError([{**err, "loc": ("body", *err["loc"])}
                                      for err in e.errors(include_url=False)]) from None


async def read_json(request: Request, model: type[Model], required: bool = True) -> Model | None:
    """The request's body as ``model``, parsed on a worker thread; None for an absent optional body."""
    body = await request.body()
    if not body and not required:
        return None
    if body:
        require_json(request.headers.get("content-type"))
    return await anyio.to_thread.run_sync(parse_body, model, body)


def document_bodies(app: FastAPI, *models: type[BaseModel]) -> None:
    """Add ``models`` (and the models they use) to ``app``'s OpenAPI components, keeping FastAPI's own."""
    build = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = build()
            _, defs = models_json_schema([(m, "validation") for m in models],
                                         ref_template="#/components/schemas/{model}")
            known = schema.setdefault("components", {}).setdefault("schemas", {})
            for name, definition in defs.get("$defs", {}).items():
                known.setdefault(name, definition)
        return app.openapi_schema

    app.openapi = openapi
