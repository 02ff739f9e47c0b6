"""Named dependency aliases for route handlers."""
from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from cairn.server.manager import SessionManager
from cairn.server.products import MapProducts
from cairn.server.settings import Settings


def get_manager(request: Request) -> SessionManager:
    return request.app.state.manager


def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_products(request: Request) -> MapProducts:
    return request.app.state.products


ManagerDep = Annotated[SessionManager, Depends(get_manager)]
SettingsDep = Annotated[Settings, Depends(get_app_settings)]
ProductsDep = Annotated[MapProducts, Depends(get_products)]
