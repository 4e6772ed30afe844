"""The A/B viewer: a web page (``GET /ui``) that shows hivt and pop predicting side by side.

``routes.mount_ui(app)`` adds the page, its static files and the small scene and
session endpoints it needs; predictions come from the public ``POST /v1/compare``.
"""
