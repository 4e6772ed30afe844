"""Operations: settings, API keys and tenants, per-tenant limits, Prometheus metrics."""
