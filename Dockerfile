# The paintlab image: every production process (api, worker, scheduler, rig daemon, simulated dome)
# runs this image with a different command (docker-compose.yml).

# The dashboard, built once with the lockfile's exact dependencies.
FROM node:20-bookworm-slim AS web
WORKDIR /src/web
COPY web/package.json web/package-lock.json ./
RUN npm ci --no-audit --no-fund
COPY web/ ./
RUN npm run build

FROM python:3.11-slim-bookworm
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
RUN useradd --create-home --uid 1000 paintlab
WORKDIR /app
COPY pyproject.toml README.md ./
COPY paintlab/ paintlab/
COPY carpaint/ carpaint/
COPY rig_driver/ rig_driver/
COPY workers/ workers/
COPY store/ store/
COPY server/ server/
COPY migrations/ migrations/
# Editable, so that the code finds migrations/ and web/dist/ beside it, as in a checkout.
RUN pip install -e .
COPY --from=web /src/web/dist web/dist
ENV PAINTLAB_DATA_DIR=/data
RUN mkdir -p /data && chown paintlab /data
USER paintlab
VOLUME ["/data"]
EXPOSE 8000
CMD ["paintlab", "serve", "--host", "0.0.0.0"]
