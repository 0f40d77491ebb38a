# HAProxy as the gRPC-aware proxy of docker/compose.yaml (Envoy is not in Debian).
#   docker build --build-arg BASE=local/debian:bookworm -t rndf-proxy docker/proxy
ARG BASE=debian:bookworm-slim
FROM ${BASE}
# hadolint ignore=DL3008
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends haproxy \
 && rm -rf /var/lib/apt/lists/*
COPY haproxy.cfg /etc/haproxy/haproxy.cfg
# the Debian package's system user (its id is given at install time)
# hadolint ignore=DL3066
USER haproxy
EXPOSE 50051 8404
# -W -db: master-worker in the foreground, exec form: SIGTERM reaches HAProxy itself
ENTRYPOINT ["/usr/sbin/haproxy", "-W", "-db", "-f", "/etc/haproxy/haproxy.cfg"]
