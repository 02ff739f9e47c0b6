"""Request bodies parsed off the event loop, and their schemas put back into OpenAPI.

FastAPI parses and validates a declared body on the event loop: for a batch of
a few megabytes that is a second of CPU during which no other request is
served. A route that takes the raw body instead calls :func:`parse_body` on a
worker thread; it raises the same ``RequestValidationError`` FastAPI would, so
clients see the same 422 problems. :func:`document_bodies` adds the models to
the OpenAPI components, where the route's ``openapi_extra`` refers to them.
"""
from __future__ import annotations

import json
from typing import TypeVar

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError
from pydantic.json_schema import models_json_schema

Model = TypeVar("Model", bound=BaseModel)


def json_body(model: type[BaseModel]) -> dict:
    """``openapi_extra`` of a route whose required JSON body is ``model`` (see :func:`document_bodies`)."""
    return {"requestBody": {"required": True, "content": {
        "application/json": {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}}}}}


def parse_body(model: type[Model], body: bytes) -> Model:
    """``model`` from a JSON body; RequestValidationError (422 problem) naming the fields otherwise."""
    try:
        data = json.loads(body)
    except (ValueError, UnicodeDecodeError) as e:
        raise RequestValidationError([{"type": "json_invalid", "loc": ("body", getattr(e, "pos", 0)),
                                       "msg": "JSON decode error", "input": {}, "ctx": {"error": str(e)}}]) from None
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise RequestValidationError([{**err, "loc": ("body", *err["loc"])}
                                      for err in e.errors(include_url=False)]) from None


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
