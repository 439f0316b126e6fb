#!/usr/bin/env bash
# Get a dataset into data/ (or --out DIR).
#
#   bash data/get_dataset.sh                         generate the default synthetic dataset
#                                                    (400 samples, seed 0, physics engine)
#   bash data/get_dataset.sh --url URL --sha256 HEX  download an archive (.tar.gz/.tgz/.tar/.zip) of a
#                                                    dataset in the report's layout, verify, unpack
# Options: --out DIR, --force (replace an existing dataset), --workers N (generation, default 2),
#          and any other option is passed to python -m data.synthetic (e.g. --engine procedural).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(dirname "$here")"
out="$here"
url=""
sha=""
force=0
workers=2
extra=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --url) url="${2:?--url needs a value}"; shift 2 ;;
    --sha256) sha="${2:?--sha256 needs a value}"; shift 2 ;;
    --out) out="${2:?--out needs a value}"; shift 2 ;;
    --force) force=1; shift ;;
    --workers) workers="${2:?--workers needs a value}"; shift 2 ;;
    -h|--help) sed -n '2,11p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) extra+=("$1"); shift ;;
  esac
done
# relative to where the command was given, in both modes (generation runs from the repository root)
[[ "$out" = /* ]] || out="$PWD/$out"

has_dataset() {
  local d
  for d in "$1/train_dataset" "$1/val_dataset"; do
    if [[ -d "$d" ]] && [[ -n "$(ls -A "$d" 2>/dev/null)" ]]; then return 0; fi
  done
  [[ -e "$1/meta.json" ]]
}

# SHA-256 over the sample files in a fixed order (data/files/layout.py, fingerprint_manifest): equal fingerprints
# mean byte-identical datasets
fp=""
print_fingerprint() {
  fp="$(PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}" python -m data.files.layout --fingerprint "$out")"
  echo "dataset fingerprint of $out (SHA-256 of its sample files): $fp"
}

if [[ -z "$url" ]]; then
  [[ -n "$sha" ]] && { echo "error: --sha256 goes with --url" >&2; exit 2; }
  args=(--out "$out" --num 400 --seed 0 --workers "$workers")
  [[ $force -eq 1 ]] && args+=(--force)
  cd "$root"
  python -m data.synthetic "${args[@]}" "${extra[@]+"${extra[@]}"}"
  print_fingerprint
  # which machine's known default dataset this is (data/synthetic/fingerprints.py), or what a mismatch means
  python -m data.synthetic.fingerprints "$out" "$fp"
  exit 0
fi

# --- download mode ---------------------------------------------------------------
if [[ ! "$sha" =~ ^[0-9a-fA-F]{64}$ ]]; then
  echo "error: --url needs --sha256 with the archive's 64-hex-digit SHA-256" >&2
  exit 2
fi
if has_dataset "$out" && [[ $force -ne 1 ]]; then
  echo "error: $out already holds a dataset; use --force to replace it" >&2
  exit 1
fi
made_out=0
[[ -d "$out" ]] || made_out=1
mkdir -p "$out"
tmp="$(mktemp -d "$out/.download.XXXXXX")"
# a failed download leaves nothing behind: its temp folder, and --out itself when this run made it
trap 'rm -rf "$tmp"; if [[ $made_out -eq 1 ]]; then rmdir "$out" 2>/dev/null || true; fi' EXIT
archive="$tmp/archive"
# shellcheck source=../utils/fetch_verified.sh
source "$root/utils/fetch_verified.sh"
fetch_verified "$url" "$sha" "$archive" || exit 1
mkdir "$tmp/x"
case "$url" in
  *.zip) python -c 'import sys, zipfile; zipfile.ZipFile(sys.argv[1]).extractall(sys.argv[2])' "$archive" "$tmp/x" ;;
  *) tar -xf "$archive" -C "$tmp/x" --no-same-owner ;;
esac
# the archive may hold train_dataset/ and val_dataset/ at its top or one folder down
src="$tmp/x"
if [[ ! -d "$src/train_dataset" ]]; then
  inner="$(find "$tmp/x" -mindepth 2 -maxdepth 2 -type d -name train_dataset | head -n 1)"
  [[ -n "$inner" ]] && src="$(dirname "$inner")"
fi
if [[ ! -d "$src/train_dataset" || ! -d "$src/val_dataset" ]]; then
  echo "error: the archive has no train_dataset/ and val_dataset/ folders (the report's layout)" >&2
  exit 1
fi
for d in train_dataset val_dataset; do
  rm -rf "${out:?}/$d"
  mv "$src/$d" "$out/$d"
done
# the replaced dataset's records go with it: a meta.json (or mix.json) left behind would describe other samples
rm -f "$out/meta.json" "$out/mix.json"
if [[ -f "$src/meta.json" ]]; then mv "$src/meta.json" "$out/meta.json"; fi
echo "unpacked into $out: $(ls "$out/train_dataset" | grep -c '\.csv$') train / $(ls "$out/val_dataset" | grep -c '\.csv$') val samples"
print_fingerprint
