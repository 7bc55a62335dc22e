"""Constants shared by the keyring tests (imported as a plain module)."""

from __future__ import annotations

import datetime as dt

NOW = dt.datetime(2026, 6, 1, 12, 0, 0, tzinfo=dt.UTC)
"""The injected 'now' of every keyring test."""

GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
subscribe = ["fleet/*/telemetry/**"]

[[grant]]
role = "uav"
publish = ["fleet/${name}/telemetry/**"]
subscribe = ["fleet/${name}/cmd/**"]

[[grant]]
name = "logger"
subscribe = ["**"]
"""
