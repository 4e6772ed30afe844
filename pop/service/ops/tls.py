"""TLS for the two servers, from the settings: the PEM files read once at startup (a missing
or unreadable file is a setting error that names its variable), then uvicorn's ``ssl_*``
arguments for HTTPS and gRPC's server credentials for the secure port."""

from __future__ import annotations

import ssl
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc

from pop.service.ops.settings import Settings, SettingsError


@dataclass(frozen=True)
class TlsFiles:
    cert: Path
    key: Path
    client_ca: Path | None

    @classmethod
    def of(cls, settings: Settings) -> TlsFiles | None:
        """The settings' files, each checked readable; None without TLS."""
        if settings.tls_cert_file is None or settings.tls_key_file is None:
            return None
        named = {
            "POP_TLS_CERT_FILE": settings.tls_cert_file,
            "POP_TLS_KEY_FILE": settings.tls_key_file,
            "POP_TLS_CLIENT_CA_FILE": settings.tls_client_ca_file,
        }
        for variable, path in named.items():
            if path is not None:
                try:
                    path.read_bytes()
                except OSError as e:
                    raise SettingsError(f"{variable}={path}: {e.strerror or e}") from e
        return cls(settings.tls_cert_file, settings.tls_key_file, settings.tls_client_ca_file)

    def uvicorn_options(self) -> dict[str, Any]:
        options: dict[str, Any] = {"ssl_certfile": str(self.cert), "ssl_keyfile": str(self.key)}
        if self.client_ca is not None:
            options |= {"ssl_ca_certs": str(self.client_ca), "ssl_cert_reqs": ssl.CERT_REQUIRED}
        return options

    def grpc_credentials(self) -> grpc.ServerCredentials:
        return grpc.ssl_server_credentials(
            [(self.key.read_bytes(), self.cert.read_bytes())],
            root_certificates=self.client_ca.read_bytes() if self.client_ca else None,
            require_client_auth=self.client_ca is not None,
        )
