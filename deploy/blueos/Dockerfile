# The ROV vision companion as a BlueOS extension (docs/blueos.md).
#
# Built by deploy/blueos/build_image.sh on a debootstrapped bookworm base (no registry):
#   sudo deploy/blueos/build_image.sh --platform linux/arm/v7
# The context is the repository's root (.dockerignore keeps only what is installed).
# Without the script, BASE defaults to Debian's bookworm-slim image from a registry.
ARG BASE=debian:bookworm-slim
FROM ${BASE}

ARG VERSION=0.1.0
# deploy/install.sh --opencv: debian (Debian's python3-opencv; the only route on 32-bit ARM;
# its dependencies, VTK, Qt, Mesa among them, are most of the image) or pypi (the
# opencv-python-headless and numpy wheels; amd64 and arm64 only)
ARG OPENCV=debian
ARG WEBSITE_URL=""
ARG README_URL=""

ENV DEBIAN_FRONTEND=noninteractive PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1

# The layer that changes least first: Debian's packages that deploy/install.sh's Debian
# route installs (it finds them installed below), so that a change of the source does not
# fetch them again. CA certificates found in /usr/local/share/ca-certificates/build (the
# build machine's, put there by build_image.sh) are trusted while building only.
# dpkg leaves out what a headless OpenCV never loads (Debian's path-exclude, the packages
# stay installed): Mesa's DRI drivers (opened by OpenGL only) with LLVM and Z3, which only
# they link, and PROJ's data (GDAL's map projections): some 180 MB.
RUN set -eu; \
    printf 'path-exclude %s\n' '/usr/lib/*/dri/*' '/usr/lib/*/libLLVM-*.so*' \
      '/usr/lib/*/libz3.so*' '/usr/share/proj/*' > /etc/dpkg/dpkg.cfg.d/90rov-companion-headless; \
    apt-get update -q; \
    apt-get upgrade -y -qq; \
    if [ "$OPENCV" = debian ]; then cv="python3-numpy python3-opencv"; else cv=; fi; \
    apt-get install -y -qq --no-install-recommends ca-certificates python3 python3-venv $cv; \
    apt-get clean; \
    rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin /var/log/apt /var/log/dpkg.log

COPY . /opt/companion/src
# The same installer as on a Raspberry Pi: a venv in /opt/companion (--system-site-packages
# on the Debian route), pip for the rest (pymavlink, pyserial, aiohttp). The user companion gets
# uid 1000 (pi on a BlueOS vehicle, so the files on the bind mount are pi's) and the group
# video (gid 44 in Debian and Raspberry Pi OS alike) for the cameras.
RUN set -eu; \
    update-ca-certificates >/dev/null; \
    PIP_CERT=/etc/ssl/certs/ca-certificates.crt \
      /opt/companion/src/deploy/install.sh --prefix /opt/companion --opencv "$OPENCV"; \
    rm -rf /usr/local/share/ca-certificates/build; \
    update-ca-certificates --fresh >/dev/null; \
    groupadd --gid 1000 companion; \
    useradd --uid 1000 --gid 1000 --groups video --no-create-home --home-dir /data \
      --shell /usr/sbin/nologin companion; \
    cd /opt/companion/src && rm -rf build ./*.egg-info; \
    rm -rf /var/lib/apt/lists/* /var/log/apt /var/log/dpkg.log /root/.cache /tmp/*; \
    find /opt/companion -name __pycache__ -prune -exec rm -rf {} +; \
    /opt/companion/venv/bin/companion check-config /opt/companion/src/config/companion.toml \
      >/dev/null

ENTRYPOINT ["/opt/companion/src/deploy/blueos/entrypoint.sh"]

# BlueOS's extension labels (its Extensions Manager reads them from the image).
# permissions is the container's Docker create configuration: the host's network (the page
# on port 9271, MAVLink from BlueOS's router on loopback), the bind mount of the
# configuration, tlogs and recordings, and the cameras: /dev bound in (a camera plugged in
# later appears) with the device cgroup opened only to Video4Linux (major 81); not
# privileged, no capabilities added.
LABEL version="${VERSION}"
LABEL permissions='{\
  "HostConfig": {\
    "NetworkMode": "host",\
    "Binds": [\
      "/usr/blueos/extensions/rov-companion:/data",\
      "/dev:/dev"\
    ],\
    "DeviceCgroupRules": ["c 81:* rmw"]\
  }\
}'
LABEL authors='[{"name": "ROV vision companion developers", "email": ""}]'
LABEL company='{"about": "Vision sensor for ArduSub ROVs: line following, ground velocity and laser altitude", "name": "ROV vision companion", "email": ""}'
LABEL type="device-integration"
LABEL tags='["positioning", "navigation", "vision", "rangefinder"]'
LABEL readme="${README_URL}"
LABEL links="{\"website\": \"${WEBSITE_URL}\", \"support\": \"${WEBSITE_URL}\"}"
LABEL requirements="core >= 1.1"
