#!/usr/bin/env bash
# Model weights.
#
#   bash checkpoints/get_weights.sh
#       verify the shipped model checkpoints/best_ckpt/model.pth against the SHA-256 below and say where it is
#   bash checkpoints/get_weights.sh --url URL --sha256 HEX [--out PATH] [--force]
#       download other weights (e.g. MPII hg_s2_b1 for --pretrained), verify their SHA-256, write them to
#       PATH (default checkpoints/downloaded/<file name>); an existing file is kept unless --force
#
# Nothing here runs by itself: a download happens only when you run this with --url.
set -euo pipefail

SHIPPED_SHA256="34b1bde809982e53e2d2a4b1bdf2b6a685e1b24bcf43c9f57e8e4ef7706795c0"

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
url=""
sha=""
out=""
force=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --url) url="${2:?--url needs a value}"; shift 2 ;;
    --sha256) sha="${2:?--sha256 needs a value}"; shift 2 ;;
    --out) out="${2:?--out needs a value}"; shift 2 ;;
    --force) force=1; shift ;;
    -h|--help) sed -n '2,10p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) echo "error: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done

if [[ -z "$url" ]]; then
  model="$here/best_ckpt/model.pth"
  if [[ ! -f "$model" ]]; then
    echo "error: $model is missing (it ships with the repository; restore it with git checkout)" >&2
    exit 1
  fi
  got="$(sha256sum "$model" | cut -d' ' -f1)"
  if [[ "$got" != "$SHIPPED_SHA256" ]]; then
    echo "error: $model has SHA-256 $got, expected $SHIPPED_SHA256 (modified or truncated)" >&2
    exit 1
  fi
  echo "shipped model OK: $model ($(du -h "$model" | cut -f1), SHA-256 $got)"
  echo "evaluate it with: python main.py --train False --ckpt $model"
  exit 0
fi

if [[ ! "$sha" =~ ^[0-9a-fA-F]{64}$ ]]; then
  echo "error: --url needs --sha256 with the file's 64-hex-digit SHA-256" >&2
  exit 2
fi
[[ -z "$out" ]] && out="$here/downloaded/$(basename "${url%%\?*}")"
if [[ -e "$out" && $force -ne 1 ]]; then
  echo "error: $out already exists; use --force to replace it" >&2
  exit 1
fi
mkdir -p "$(dirname "$out")"
tmp="$(mktemp "$(dirname "$out")/.download.XXXXXX")"
trap 'rm -f "$tmp"' EXIT
# shellcheck source=../utils/fetch_verified.sh
source "$here/../utils/fetch_verified.sh"
fetch_verified "$url" "$sha" "$tmp" || exit 1
mv "$tmp" "$out"
trap - EXIT
echo "saved $out (SHA-256 $FETCHED_SHA256)"
