# Prometheus for the compose federation, built here so that `docker compose up` pulls nothing.
#
# By default it is Debian's `prometheus` package on the fedvru image's base (BASE_IMAGE): what
# that base needs - the local fedvru-base:bookworm of deploy/build-base-image.sh, or the pulled
# python:3.11-slim-bookworm - plus a Debian mirror for apt, the same one debootstrap used. With
# PROMETHEUS_IMAGE=prom/prometheus:v2.53.0 (FEDVRU_PROMETHEUS_IMAGE in compose) it is the
# official image instead, pulled from Docker Hub; it brings its binary, so nothing is installed.
#
# Either runs as nobody (65534) and keeps its data in /prometheus, as the official image always
# did, so a `prometheus` volume from either one works with the other. Compose mounts the
# configuration (deploy/prometheus) on /etc/prometheus and passes the flags.

ARG BASE_IMAGE=python:3.11-slim-bookworm
ARG PROMETHEUS_IMAGE=
FROM ${PROMETHEUS_IMAGE:-$BASE_IMAGE}
RUN command -v prometheus >/dev/null || { \
      apt-get update \
   && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends prometheus \
   && apt-get clean && rm -rf /var/lib/apt/lists/* \
   && install -d -o nobody -g nogroup /prometheus; }
USER nobody
EXPOSE 9090
ENTRYPOINT ["prometheus"]
