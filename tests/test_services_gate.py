"""The gate that turns a missing service into a skip on a laptop and a failure in CI."""

from __future__ import annotations

import pytest

from tests import services


def test_present_service_returns_its_address(monkeypatch):
    monkeypatch.setenv("AEGIS_TEST_POSTGRES", "postgresql://u@127.0.0.1:1/x")
    assert services.service("postgres") == "postgresql://u@127.0.0.1:1/x"


def test_absent_service_skips_with_reason(monkeypatch):
    monkeypatch.delenv("AEGIS_TEST_MLFLOW", raising=False)
    monkeypatch.delenv("AEGIS_REQUIRE_SERVICES", raising=False)
    with pytest.raises(pytest.skip.Exception, match="no MLflow tracking server"):
        services.service("mlflow")


def test_absent_service_fails_when_required(monkeypatch):
    monkeypatch.delenv("AEGIS_TEST_SLURM", raising=False)
    monkeypatch.setenv("AEGIS_REQUIRE_SERVICES", "1")
    with pytest.raises(pytest.fail.Exception, match="AEGIS_TEST_SLURM is unset"):
        services.service("slurm")


def test_the_image_built_after_the_suite_skips_in_it_even_when_services_are_required(monkeypatch):
    monkeypatch.delenv("AEGIS_TEST_DOCKER", raising=False)
    monkeypatch.setenv("AEGIS_REQUIRE_SERVICES", "1")
    with pytest.raises(pytest.skip.Exception, match="no aegis image"):
        services.service("docker")
