"""The API key every client sends, given or from the environment.

A key goes as ``Authorization: Bearer <key>`` (an HTTP header, or gRPC metadata), one of the
two forms the service accepts. Without an explicit ``api_key`` the clients read
``POP_API_KEY``; with neither they send none (a service without keys needs none).
"""

from __future__ import annotations

import os

API_KEY_ENV = "POP_API_KEY"


def resolve_api_key(api_key: str | None) -> str | None:
    """``api_key``, else ``$POP_API_KEY``, else None; an empty value means none."""
    key = api_key if api_key is not None else os.environ.get(API_KEY_ENV)
    return key or None


def authorization(api_key: str | None) -> dict[str, str]:
    """The header (or metadata entry, lower-case) that carries the key; empty without one."""
    key = resolve_api_key(api_key)
    return {"authorization": f"Bearer {key}"} if key else {}
