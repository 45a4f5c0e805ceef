# The tracking services of compose.yaml: MLflow's server and optuna-dashboard, with the
# PostgreSQL drivers: psycopg 3, which SQLAlchemy 2.1 picks for compose's postgresql:// URLs, and
# psycopg2 for postgresql+psycopg2://. Versions match the project's environment (client and server alike).
# BASE as in ../Dockerfile: python:3.11-slim, or CI's Debian base (infra/ci/docker.sh).
ARG BASE=python:3.11-slim
FROM ${BASE}

ARG MLFLOW_VERSION=3.18.0
ARG OPTUNA_VERSION=5.1.0
ARG OPTUNA_DASHBOARD_VERSION=0.21.0
# pip's own settings, only when given (CI: a local wheelhouse); not kept in the image
ARG PIP_NO_INDEX
ARG PIP_FIND_LINKS

RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

RUN pip install --no-cache-dir \
        "mlflow==${MLFLOW_VERSION}" \
        "optuna==${OPTUNA_VERSION}" \
        "optuna-dashboard==${OPTUNA_DASHBOARD_VERSION}" \
        "psycopg[binary]>=3.2,<4" \
        "psycopg2-binary>=2.9,<3"

RUN useradd --create-home --uid 1000 aegis \
    && mkdir /mlartifacts && chown aegis /mlartifacts
USER aegis
WORKDIR /home/aegis
