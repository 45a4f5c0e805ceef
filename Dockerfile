# aegis on CPU: `docker build -t aegis .` then `docker run --rm aegis --help`.
# With the tracking stack of infra/compose.yaml: `docker compose --profile jobs run --rm aegis ...`.
FROM python:3.11-slim

# A C++ compiler for torch.compile's CPU kernels (the compiled training step); without it the
# step runs eager and says so once.
RUN apt-get update && apt-get install -y --no-install-recommends g++ && rm -rf /var/lib/apt/lists/*

# The CPU build of torch first and on its own, so the resolver never pulls a CUDA build.
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

WORKDIR /opt/aegis
COPY pyproject.toml ./
COPY aegis ./aegis
RUN pip install --no-cache-dir ".[postgres]"

ENV PYTHONUNBUFFERED=1
WORKDIR /work
ENTRYPOINT ["aegis"]
CMD ["--help"]
