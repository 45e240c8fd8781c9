# railbrake-hil in a container, for hosts whose kernel has vcan.
#
# Build from the repository root (needs BuildKit, the default since Docker 23):
#   docker build -f docker/Dockerfile -t railbrake-hil .
# Behind a TLS-intercepting proxy, hand pip the host's CA bundle as a build secret:
#   docker build --secret id=pip_cert,src=/etc/ssl/certs/ca-certificates.crt \
#       -f docker/Dockerfile -t railbrake-hil .
# Run against the host's vcan0 (the kernel, hence vcan, is the host's):
#   sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set vcan0 mtu 72 up
#   docker run --rm --network host -v "$PWD/runs:/work/runs" railbrake-hil \
#       hil run case1 --bus socketcan:vcan0 --end 2
# The embedded bus needs no vcan:  docker run --rm railbrake-hil hil run case2
FROM debian:bookworm-slim

# gcc and python3-dev: pip compiles the reference loop (hil.harness._fastref); without
# them it installs the pure-Python loop, which gives the same trace
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv python3-pip \
        python3-dev gcc libc6-dev can-utils iproute2 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/railbrake-hil
COPY pyproject.toml setup.py README.md ./
COPY dbc ./dbc
COPY src ./src
# Optional build secret "pip_cert": a CA bundle for pip, for hosts behind a TLS-intercepting
# proxy. It is mounted only for this step and is not stored in the image; without it pip
# uses the image's own CA bundle.
RUN --mount=type=secret,id=pip_cert \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
 && python3 -m venv /opt/venv \
 && /opt/venv/bin/pip install --no-cache-dir . \
 && /opt/venv/bin/hil scenarios \
 && /opt/venv/bin/hil run case1 --end 0.05 --out /tmp/smoke --no-figures > /dev/null \
 && test -s /tmp/smoke/capture.log && rm -rf /tmp/smoke

ENV PATH=/opt/venv/bin:$PATH MPLBACKEND=Agg
WORKDIR /work
CMD ["hil", "--help"]
