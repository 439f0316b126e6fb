# Sourced by data/get_dataset.sh and checkpoints/get_weights.sh.
# fetch_verified URL SHA256 FILE: download URL to FILE and check its SHA-256; on failure print why,
# leave FILE for the caller's cleanup and return 1. Sets FETCHED_SHA256.
fetch_verified() {
  local url="$1" sha="$2" file="$3"
  echo "downloading $url"
  if ! curl -fL --retry 3 -o "$file" "$url"; then
    echo "error: download failed: $url" >&2
    return 1
  fi
  FETCHED_SHA256="$(sha256sum "$file" | cut -d' ' -f1)"
  if [[ "${FETCHED_SHA256,,}" != "${sha,,}" ]]; then
    echo "error: checksum mismatch for $url: expected $sha, got $FETCHED_SHA256; nothing written" >&2
    return 1
  fi
}
