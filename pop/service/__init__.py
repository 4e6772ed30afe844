"""The prediction service: HTTP and gRPC over one request core (README, Architecture).

Rooms: ``http/`` and ``rpc/`` (the transports), ``ui/`` (the viewer), ``request/`` (the
request path), ``inference/`` (models and the one worker), ``state/`` (tracks, maps, A/B
tallies), ``ops/`` (settings, tenants, limits, metrics); ``assembly`` builds them all,
``process`` runs both transports in one process, ``cli`` is ``pop serve``.
"""
