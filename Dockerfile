# aegis on CPU: `docker build -t aegis .` then `docker run --rm aegis --help`.
# With the tracking stack of infra/compose.yaml: `docker compose --profile jobs run --rm aegis ...`.
# BASE is any image with python3 (3.11+) and its venv module and headers: Docker Hub's
# python:3.11-slim by default; CI builds on a Debian base of its own (infra/ci/docker.sh).
ARG BASE=python:3.11-slim
FROM ${BASE}

# pip reads these only when given with --build-arg (CI: PIP_NO_INDEX=1 and a local wheelhouse
# as PIP_FIND_LINKS); they are not kept in the image.
ARG PIP_NO_INDEX
ARG PIP_FIND_LINKS

# A C++ compiler for torch.compile's CPU kernels (the compiled training step); without it the
# step runs eager and says so once. Skipped when the base already has one.
RUN command -v g++ >/dev/null || (apt-get update && apt-get install -y --no-install-recommends g++ && rm -rf /var/lib/apt/lists/*)

# A venv, so that a base whose python3 is Debian's (externally managed) takes pip installs too.
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

# The CPU build of torch first and on its own, named by its +cpu label, so the resolver never
# pulls a CUDA build.
RUN pip install --no-cache-dir torch==2.13.0+cpu --index-url https://download.pytorch.org/whl/cpu

WORKDIR /opt/aegis
COPY pyproject.toml README.md ./
COPY aegis ./aegis
RUN pip install --no-cache-dir ".[postgres]"

ENV PYTHONUNBUFFERED=1
WORKDIR /work
ENTRYPOINT ["aegis"]
CMD ["--help"]
