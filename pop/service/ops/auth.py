"""API keys and tenants: who is calling, for both transports.

Keys come from ``POP_API_KEYS`` (``key1=tenantA,key2=tenantB``) and/or the file
``POP_API_KEYS_FILE`` (the same pairs, one per line or comma separated; ``#`` starts a
comment). Each key names its tenant; several keys may share a tenant (rotation). A key is
sent as ``Authorization: Bearer <key>`` or ``X-API-Key: <key>`` (HTTP headers, gRPC
metadata). Candidates are compared with :func:`hmac.compare_digest` on SHA-256 digests
against every configured key, so the time taken says nothing about which key (or which
prefix, or which length) came close.

The tenant rule, one for both transports:

- keys configured: the key decides the tenant; a missing or unknown key is refused (HTTP
  401 with ``WWW-Authenticate``, gRPC UNAUTHENTICATED). ``POP_TENANT_HEADER`` is ignored
  then: a caller cannot choose another tenant by a header.
- no keys, ``POP_TENANT_HEADER`` set: the header (gRPC: metadata of the same name, lower
  case) names the tenant, for a trusted gateway that has authenticated the caller.
- neither: every caller is tenant ``default`` (the service as it was).

The transports apply it before any work: :class:`pop.service.http.middleware.TenantGate`
(before the body is read) and :class:`pop.service.rpc.gate.GrpcTenantGate` (a server
interceptor), each also holding the caller to the per-tenant limits of
:mod:`pop.service.ops.limits`. Health, readiness, metrics, the OpenAPI docs, the viewer's page
and the gRPC health and reflection services stay open.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Mapping

from pop.service.errors import RequestError, ServiceError
from pop.service.ops.settings import Settings, SettingsError

DEFAULT_TENANT = "default"  # every caller's tenant when neither keys nor a header name one
MAX_TENANT_CHARS = 128
API_KEY_HEADER = "x-api-key"


class Unauthenticated(ServiceError):
    """No key, or a key that is not configured: nothing ran. HTTP 401, gRPC UNAUTHENTICATED."""

    status = 401
    code = "unauthenticated"
    headers = {"WWW-Authenticate": 'Bearer realm="pop"'}


def parse_keys(text: str, source: str) -> dict[str, str]:
    """``key=tenant`` pairs (comma or newline separated, ``#`` comments) → key → tenant;
    ``source`` names the setting in errors (never the key itself)."""
    keys: dict[str, str] = {}
    for n, raw_line in enumerate(text.splitlines(), 1):
        for part in raw_line.split("#", 1)[0].split(","):
            part = part.strip()
            if not part:
                continue
            key, sep, tenant = (s.strip() for s in part.partition("="))
            where = f"{source} (line {n})" if "\n" in text.strip() else source
            if not sep or not key or not tenant:
                raise SettingsError(f"{where}: expected key=tenant pairs")
            if len(tenant) > MAX_TENANT_CHARS:
                raise SettingsError(f"{where}: tenant longer than {MAX_TENANT_CHARS} characters")
            if not key.isascii() or not key.isprintable() or " " in key:
                raise SettingsError(f"{where}: keys are printable ASCII without spaces")
            if keys.get(key, tenant) != tenant:
                raise SettingsError(f"{where}: one key is given for two tenants")
            keys[key] = tenant
    return keys


def load_keys(settings: Settings) -> dict[str, str]:
    keys: dict[str, str] = {}
    if settings.api_keys:
        keys.update(parse_keys(settings.api_keys, "POP_API_KEYS"))
    if settings.api_keys_file is not None:
        try:
            text = settings.api_keys_file.read_text()
        except OSError as e:
            raise SettingsError(f"POP_API_KEYS_FILE={settings.api_keys_file}: {e}") from e
        for key, tenant in parse_keys(text, f"POP_API_KEYS_FILE={settings.api_keys_file}").items():
            if keys.get(key, tenant) != tenant:
                raise SettingsError("POP_API_KEYS and POP_API_KEYS_FILE give one key two tenants")
            keys[key] = tenant
    if (settings.api_keys or settings.api_keys_file) and not keys:
        raise SettingsError("POP_API_KEYS / POP_API_KEYS_FILE: set but no key=tenant pair")
    return keys


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8", "surrogateescape")).digest()


class Tenants:
    """The tenant of a call, from its key or its tenant header (see the module's rule)."""

    def __init__(self, settings: Settings) -> None:
        self._keys = [(_digest(k), t) for k, t in load_keys(settings).items()]
        self.header_name = settings.tenant_header or None
        self.header = (settings.tenant_header or "").lower() or None

    @property
    def keys_required(self) -> bool:
        return bool(self._keys)

    def resolve(self, values: Mapping[str, str], where: str) -> str:
        """``values``: the call's headers or metadata, lower-case names; ``where`` is
        ``headers`` or ``metadata`` (for field paths)."""
        if self._keys:
            return self._by_key(values, where)
        if self.header is None:
            return DEFAULT_TENANT
        value = values.get(self.header, "")
        if len(value) > MAX_TENANT_CHARS:
            name = self.header_name if where == "headers" else self.header
            raise RequestError.at(f"{where}.{name}", f"at most {MAX_TENANT_CHARS} characters")
        return value or DEFAULT_TENANT

    def _by_key(self, values: Mapping[str, str], where: str) -> str:
        auth = values.get("authorization", "")
        scheme, _, token = auth.strip().partition(" ")
        if auth and scheme.lower() == "bearer" and token.strip():
            key, field = token.strip(), f"{where}.authorization"
        elif values.get(API_KEY_HEADER):
            key, field = values[API_KEY_HEADER].strip(), f"{where}.{API_KEY_HEADER}"
        else:
            raise Unauthenticated.at(
                f"{where}.authorization",
                "an API key is required: send 'Authorization: Bearer <key>' or 'X-API-Key: <key>'",
            )
        candidate = _digest(key)
        found = None
        for digest, tenant in self._keys:  # every key, match or not: constant time
            if hmac.compare_digest(digest, candidate):
                found = tenant
        if found is None:
            raise Unauthenticated.at(field, "unknown API key")
        return found
