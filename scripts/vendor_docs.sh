#!/usr/bin/env bash
# Vendor the API-docs assets from the npm registry into service/static/vendor/ (served at /docs and /redoc, so the
# docs work offline): Swagger UI (swagger-ui-dist) and ReDoc's standalone bundle.  Pinned versions, each checked
# against the registry's sha512 integrity; re-run after changing a pin.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

vendor() {  # name version integrity dest files...
  local name=$1 version=$2 integrity=$3 dest=$4; shift 4
  (cd "$tmp" && npm pack "$name@$version" --silent >/dev/null)
  local tgz="$tmp/$name-$version.tgz"
  local got="sha512-$(openssl dgst -sha512 -binary "$tgz" | base64 -w0)"
  [ "$got" = "$integrity" ] || { echo "$name-$version.tgz: integrity $got, expected $integrity" >&2; exit 1; }
  rm -rf "$tmp/package" && tar -xzf "$tgz" -C "$tmp"
  rm -rf "$dest" && mkdir -p "$dest"
  for f in "$@" LICENSE; do cp "$tmp/package/$f" "$dest/"; done
  echo "$name $version" > "$dest/VERSION"
  echo "vendored $name $version into ${dest#"$root"/}"
}

vendor swagger-ui-dist 5.32.0 \
  "sha512-nKZB0OuDvacB0s/lC2gbge+RigYvGRGpLLMWMFxaTUwfM+CfndVk9Th2IaTinqXiz6Mn26GK2zriCpv6/+5m3Q==" \
  "$root/service/static/vendor/swagger-ui" swagger-ui-bundle.js swagger-ui.css favicon-32x32.png
vendor redoc 2.5.0 \
  "sha512-NpYsOZ1PD9qFdjbLVBZJWptqE+4Y6TkUuvEOqPUmoH7AKOmPcE+hYjotLxQNTqVoWL4z0T2uxILmcc8JGDci+Q==" \
  "$root/service/static/vendor/redoc" bundles/redoc.standalone.js bundles/redoc.standalone.js.LICENSE.txt
