#!/bin/sh
# Build the BlueOS extension image of the ROV vision companion without pulling from any
# container registry (docs/blueos.md):
#
#   sudo deploy/blueos/build_image.sh [--platform linux/amd64|linux/arm/v7|linux/arm64]
#                                     [--tag IMAGE:TAG] [--mirror URL] [--refresh-base]
#                                     [--project-url URL] [--opencv debian|pypi]
#
# 1. debootstraps a minimal Debian bookworm root filesystem for the platform's Debian
#    architecture (amd64, armhf, arm64), cached as a tarball under
#    /var/cache/rov-companion/ (ROV_COMPANION_CACHE), outside the repository;
# 2. `docker load`s it as the base image rov-companion-base:bookworm-ARCH, labelled with
#    the platform (Docker 20.10's `docker import` labels any image with the host's);
# 3. `docker build --network host`s deploy/blueos/Dockerfile on it (build arg BASE), which
#    installs the companion with deploy/install.sh, as on a Raspberry Pi;
# 4. prints the image's size and the time each step took.
#
# The Debian mirror is the one this computer's apt uses (/etc/apt/sources.list.d/*.sources
# or /etc/apt/sources.list), unless --mirror says otherwise (needed on a host that is not
# Debian). Foreign architectures need qemu-user-static's binfmt handlers (with the F flag).
# Needs root, debootstrap, docker (the daemon running). --refresh-base debootstraps again.
# --project-url (the source's web page) goes into the labels links and readme. --opencv
# pypi (amd64, arm64) installs OpenCV's and numpy's wheels instead of Debian's packages.
set -eu

REPO=$(cd "$(dirname "$0")/../.." && pwd)
PLATFORM=linux/amd64
TAG=
MIRROR=${MIRROR:-}
REFRESH=0
PROJECT_URL=
OPENCV=debian
CACHE=${ROV_COMPANION_CACHE:-/var/cache/rov-companion}
SUITE=bookworm

die() { echo "build_image.sh: $*" >&2; exit 2; }
say() { echo "build_image.sh: $*"; }
now() { date +%s; }

while [ $# -gt 0 ]; do
  case "$1" in
    --platform) PLATFORM=${2:?--platform needs linux/amd64, linux/arm/v7 or linux/arm64}; shift 2 ;;
    --tag) TAG=${2:?--tag needs IMAGE:TAG}; shift 2 ;;
    --mirror) MIRROR=${2:?--mirror needs a Debian mirror URL}; shift 2 ;;
    --refresh-base) REFRESH=1; shift ;;
    --project-url) PROJECT_URL=${2:?--project-url needs a URL}; shift 2 ;;
    --opencv) OPENCV=${2:?--opencv needs debian or pypi}; shift 2 ;;
    -h|--help) sed -n '2,22p' "$0"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done

# The Debian architecture, and Docker's architecture and variant.
case "$PLATFORM" in
  linux/amd64) ARCH=amd64 DOCKER_ARCH=amd64 VARIANT= ;;
  linux/arm/v7) ARCH=armhf DOCKER_ARCH=arm VARIANT=v7 ;;
  linux/arm64|linux/arm64/v8) ARCH=arm64 DOCKER_ARCH=arm64 VARIANT=v8 ;;
  *) die "--platform is linux/amd64, linux/arm/v7 or linux/arm64, not $PLATFORM" ;;
esac

case "$OPENCV" in
  debian) ;;
  pypi) [ "$ARCH" != armhf ] || die "--opencv pypi: PyPI has no OpenCV or numpy wheel for armhf" ;;
  *) die "--opencv is debian or pypi, not $OPENCV" ;;
esac

VERSION=$(sed -n 's/^version *= *"\(.*\)"/\1/p' "$REPO/pyproject.toml" | head -n 1)
[ -n "$VERSION" ] || die "no version in $REPO/pyproject.toml"
[ -n "$TAG" ] || TAG="rov-vision-companion:$VERSION-$ARCH"
BASE_IMAGE="rov-companion-base:$SUITE-$ARCH"

[ "$(id -u)" = 0 ] || die "debootstrap needs root: run with sudo"
command -v debootstrap >/dev/null 2>&1 || die "debootstrap is not installed (apt-get install debootstrap)"
command -v docker >/dev/null 2>&1 || die "docker is not installed (apt-get install docker.io)"
docker info >/dev/null 2>&1 || die "the docker daemon does not answer (start dockerd)"

# The mirror apt uses here: the first URIs of a deb822 stanza (or the first deb line) that
# is not the security archive, and the security archive's, if any.
apt_uris() {
  { cat /etc/apt/sources.list.d/*.sources 2>/dev/null | sed -n 's/^URIs: *//p' | tr ' ' '\n'
    cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null |
      sed -n 's/^deb \(\[[^]]*\] \)\{0,1\}\([^ ]*\) .*/\2/p'; } | sed '/^$/d'
}
if [ -z "$MIRROR" ]; then
  grep -qs '^ID=debian' /etc/os-release || die \
    "this computer is not Debian: give a Debian mirror with --mirror URL"
  MIRROR=$(apt_uris | grep -v security | head -n 1)
  [ -n "$MIRROR" ] || die "no Debian mirror found in apt's sources: give one with --mirror URL"
fi
SECURITY=$(apt_uris | grep security | head -n 1 || true)

if [ "$ARCH" != "$(dpkg --print-architecture 2>/dev/null || echo amd64)" ]; then
  case "$ARCH" in armhf) handler=arm ;; arm64) handler=aarch64 ;; *) handler=$ARCH ;; esac
  [ -e "/proc/sys/fs/binfmt_misc/qemu-$handler" ] || die \
    "no binfmt handler qemu-$handler for $ARCH: install qemu-user-static (and binfmt-support)"
fi

mkdir -p "$CACHE"
BASE_TAR="$CACHE/$SUITE-$ARCH-minbase.tar"
t0=$(now)
if [ "$REFRESH" = 1 ] || [ ! -s "$BASE_TAR" ]; then
  ROOT=$(mktemp -d "$CACHE/root-$ARCH.XXXXXX")
  # debootstrap mounts proc and sys (and may bind /dev) in the root it makes: unmount what
  # is left there before removing it, and never cross into another file system.
  cleanup() {
    awk -v r="$ROOT/" 'index($2, r) == 1 { print $2 }' /proc/mounts | sort -r |
      while read -r m; do umount -l "$m" || true; done
    rm -rf --one-file-system "$ROOT"
  }
  trap cleanup EXIT
  say "debootstrap $SUITE $ARCH (minbase) into $ROOT"
  debootstrap --variant=minbase --arch="$ARCH" "$SUITE" "$ROOT" "$MIRROR" \
    > "$CACHE/debootstrap-$ARCH.log" 2>&1 || {
    tail -n 20 "$CACHE/debootstrap-$ARCH.log" >&2; die "debootstrap failed (log: $CACHE/debootstrap-$ARCH.log)"; }
  {
    echo "deb $MIRROR $SUITE main"
    echo "deb $MIRROR $SUITE-updates main"
    [ -z "$SECURITY" ] || echo "deb $SECURITY $SUITE-security main"
  } > "$ROOT/etc/apt/sources.list"
  # What a container needs none of: apt's caches, documentation, locales but C.
  printf '%s\n' 'APT::Install-Recommends "false";' 'APT::Install-Suggests "false";' \
    'Acquire::Languages "none";' \
    > "$ROOT/etc/apt/apt.conf.d/90rov-companion"
  printf '%s\n' 'path-exclude /usr/share/doc/*' 'path-include /usr/share/doc/*/copyright' \
    'path-exclude /usr/share/man/*' 'path-exclude /usr/share/locale/*' \
    'path-exclude /usr/share/info/*' > "$ROOT/etc/dpkg/dpkg.cfg.d/90rov-companion"
  rm -rf "$ROOT"/var/cache/apt/archives/*.deb "$ROOT"/var/lib/apt/lists/* \
    "$ROOT"/usr/share/doc/* "$ROOT"/usr/share/man/* "$ROOT"/usr/share/info/* \
    "$ROOT"/usr/share/locale/*
  tar --numeric-owner --one-file-system -C "$ROOT" -cf "$BASE_TAR.tmp" .
  mv "$BASE_TAR.tmp" "$BASE_TAR"
  cleanup; trap - EXIT
  docker image rm -f "$BASE_IMAGE-localca" "$BASE_IMAGE" >/dev/null 2>&1 || true
  say "base root filesystem $BASE_TAR ($(du -h "$BASE_TAR" | cut -f1)) in $(( $(now) - t0 )) s"
else
  say "base root filesystem from the cache: $BASE_TAR"
fi
t1=$(now)
# The base image: the tarball as the one layer of a `docker save` archive whose image
# configuration names the platform, so that `docker build --platform` accepts it and every
# layer built on it inherits it (`docker import --platform` of Docker 20.10 records the
# host's architecture whatever the platform, and the build then refuses its own layers).
# Its time is the tarball's, so that loading the same tarball again gives the same image
# and the build's cache holds.
base_platform() {
  docker image inspect --format '{{.Os}}/{{.Architecture}}{{if .Variant}}/{{.Variant}}{{end}}' \
    "$BASE_IMAGE" 2>/dev/null || true
}
WANT="linux/$DOCKER_ARCH${VARIANT:+/$VARIANT}"
if [ "$(base_platform)" != "$WANT" ]; then
  docker image rm -f "$BASE_IMAGE-localca" "$BASE_IMAGE" >/dev/null 2>&1 || true
  LOAD=$(mktemp -d)
  LAYER=$(basename "$BASE_TAR")
  CREATED=$(date -u -r "$BASE_TAR" +%Y-%m-%dT%H:%M:%SZ)
  DIFF_ID=$(sha256sum "$BASE_TAR" | cut -d ' ' -f 1)
  printf '{"architecture":"%s",%s"os":"linux","created":"%s",%s,%s,%s}\n' \
    "$DOCKER_ARCH" "${VARIANT:+\"variant\":\"$VARIANT\",}" "$CREATED" \
    '"config":{"Env":["PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"],"Cmd":["/bin/bash"]}' \
    "\"rootfs\":{\"type\":\"layers\",\"diff_ids\":[\"sha256:$DIFF_ID\"]}" \
    "\"history\":[{\"created\":\"$CREATED\",\"created_by\":\"debootstrap --variant=minbase --arch=$ARCH $SUITE (build_image.sh)\"}]" \
    > "$LOAD/config.json"
  printf '[{"Config":"config.json","RepoTags":["%s"],"Layers":["%s"]}]\n' \
    "$BASE_IMAGE" "$LAYER" > "$LOAD/manifest.json"
  tar -cf - -C "$LOAD" config.json manifest.json -C "$CACHE" "$LAYER" | docker load -q >/dev/null
  rm -rf "$LOAD"
  [ "$(base_platform)" = "$WANT" ] || die "the base image $BASE_IMAGE is $(base_platform), not $WANT"
  say "loaded $BASE_IMAGE ($WANT) in $(( $(now) - t1 )) s"
fi
# The build machine's locally added CA certificates (e.g. those of a proxy pip has to go
# through), for the build only: in a layer of their own above the base; the extension's
# Dockerfile trusts them while installing and drops them from its trust store after.
BUILD_BASE=$BASE_IMAGE
if ls /usr/local/share/ca-certificates/*.crt >/dev/null 2>&1; then
  CA_CTX=$(mktemp -d)
  cp /usr/local/share/ca-certificates/*.crt "$CA_CTX/"
  printf 'FROM %s\nCOPY *.crt /usr/local/share/ca-certificates/build/\n' "$BASE_IMAGE" |
    docker build -q --platform "$PLATFORM" -t "$BASE_IMAGE-localca" -f - "$CA_CTX" >/dev/null
  rm -rf "$CA_CTX"
  BUILD_BASE=$BASE_IMAGE-localca
  say "the build trusts this machine's CA certificates in /usr/local/share/ca-certificates"
fi
t2=$(now)

say "docker build $TAG on $BUILD_BASE ($PLATFORM)"
OLD_ID=$(docker image inspect --format '{{.Id}}' "$TAG" 2>/dev/null || true)
docker build --network host --platform "$PLATFORM" \
  --build-arg BASE="$BUILD_BASE" --build-arg VERSION="$VERSION" \
  --build-arg OPENCV="$OPENCV" --build-arg WEBSITE_URL="$PROJECT_URL" \
  --build-arg README_URL="${PROJECT_URL:+$PROJECT_URL/raw/HEAD/docs/blueos.md}" \
  -f "$REPO/deploy/blueos/Dockerfile" -t "$TAG" "$REPO"
t3=$(now)
# The image this build replaces under the same tag, unless a container still uses it: its
# layers shared with the new image stay (they are the build's cache).
if [ -n "$OLD_ID" ] && [ "$OLD_ID" != "$(docker image inspect --format '{{.Id}}' "$TAG")" ]; then
  docker image rm "$OLD_ID" >/dev/null 2>&1 && say "removed the image it replaces, $OLD_ID" || true
fi

SIZE=$(docker image inspect --format '{{.Size}}' "$TAG")
say "built $TAG: $(( SIZE / 1000000 )) MB ($SIZE bytes; base $(( $(docker image inspect --format '{{.Size}}' "$BASE_IMAGE") / 1000000 )) MB)"
say "time: base $(( t2 - t0 )) s, build $(( t3 - t2 )) s"
say "to carry it to the vehicle: docker save $TAG -o rov-companion.tar (docs/blueos.md)"
