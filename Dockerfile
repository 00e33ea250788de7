# isapf image for docker-compose.yml (docker users; the podman path without a registry is
# containers/build.sh + containers/Containerfile.local). Two stages: the project wheel is
# built from the source tree, the runtime stage installs that wheel (and its dependencies'
# wheels from the index) into a venv on a slim Python base. Entrypoint: `isapf`.
#   docker build -t isapf:latest .      (docker compose up --build does this)
ARG BASE=python:3.11-slim

FROM ${BASE} AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY isapf isapf
COPY agent agent
COPY anchor anchor
COPY world world
RUN python3 -m pip wheel --no-cache-dir --no-deps -w /wheels .

FROM ${BASE}
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
COPY --from=wheel /wheels /wheels
# a venv without pip of its own: the base's pip installs into it
RUN python3 -m venv --without-pip /opt/isapf \
 && python3 -m pip --python /opt/isapf/bin/python install /wheels/isapf-*.whl \
 && rm -rf /wheels \
 && /opt/isapf/bin/isapf --help >/dev/null \
 && useradd --uid 10001 --user-group --no-create-home --home-dir /nonexistent \
      --shell /usr/sbin/nologin isapf \
 && mkdir -p /runs && chown isapf:isapf /runs
ENV PATH=/opt/isapf/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib
USER isapf
WORKDIR /runs
EXPOSE 7447
ENTRYPOINT ["isapf"]
CMD ["--help"]
