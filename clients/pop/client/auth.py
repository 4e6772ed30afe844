"""The API key every client sends, given or from the environment, and the TLS settings of
its connection.

A key goes as ``Authorization: Bearer <key>`` (an HTTP header, or gRPC metadata), one of the
two forms the service accepts. Without an explicit ``api_key`` the clients read
``POP_API_KEY``; with neither they send none (a service without keys needs none).
"""

from __future__ import annotations

import os
import ssl
from pathlib import Path

API_KEY_ENV = "POP_API_KEY"
CertFiles = tuple[str | Path, str | Path]  # a client certificate (PEM) and its key (PEM)


def resolve_api_key(api_key: str | None) -> str | None:
    """``api_key``, else ``$POP_API_KEY``, else None; an empty value means none."""
    key = api_key if api_key is not None else os.environ.get(API_KEY_ENV)
    return key or None


def authorization(api_key: str | None) -> dict[str, str]:
    """The header (or metadata entry, lower-case) that carries the key; empty without one."""
    key = resolve_api_key(api_key)
    return {"authorization": f"Bearer {key}"} if key else {}


def ssl_context(ca_file: str | Path | None, client_cert: CertFiles | None) -> ssl.SSLContext:
    """For HTTPS: the system's roots or ``ca_file``'s, and the client certificate if given
    (mutual TLS)."""
    context = ssl.create_default_context(cafile=str(ca_file) if ca_file else None)
    if client_cert is not None:
        context.load_cert_chain(str(client_cert[0]), str(client_cert[1]))
    return context


def grpc_credentials(ca_file: str | Path | None, client_cert: CertFiles | None) -> tuple:
    """For a secure gRPC channel: (root certificates or None for the system's, the client's
    key or None, its certificate chain or None), as ``grpc.ssl_channel_credentials`` takes
    them."""
    roots = Path(ca_file).read_bytes() if ca_file else None
    if client_cert is None:
        return roots, None, None
    return roots, Path(client_cert[1]).read_bytes(), Path(client_cert[0]).read_bytes()
