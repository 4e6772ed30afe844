"""Helpers of the test suites (imported as ``tests.helpers.<module>``; fixtures live in the
conftest.py files): ``paths`` (the repository and the fixtures folder), ``processes``
(free ports, polling, ``redis-server`` and the real servers), ``scenes`` (AV2 fixture
scenes as request bodies)."""
