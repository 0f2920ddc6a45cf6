# Sourced by scripts/reproduce.sh and scripts/reference_model.sh: the fine-tuning dataset
# holds the base dataset's episodes, linked rather than simulated again.

# link_episodes SRC DST: hard-link (copy where links fail) every episode directory of the
# dataset SRC into DST/episodes that DST does not hold yet.
link_episodes() {
  local src="$1" dst="$2" ep dest
  mkdir -p "$dst/episodes"
  for ep in "$src/episodes"/*/; do
    [[ -d "$ep" ]] || continue
    dest="$dst/episodes/$(basename "$ep")"
    [[ -e "$dest" ]] || cp -al "$ep" "$dest" 2>/dev/null || cp -a "$ep" "$dest"
  done
}

# check_linked_data SRC DST HINT: fail, naming both values and HINT (what to change), unless
# the datasets' manifests share config_hash and sim_version (the linked episodes are only
# valid then).
check_linked_data() {
  python3 - "$1/manifest.json" "$2/manifest.json" "$3" <<'PY'
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:3])
for key in ("config_hash", "sim_version"):
    if a.get(key) != b.get(key):
        sys.exit(f"{sys.argv[2]} has {key} {b.get(key)!r} but the episodes linked from "
                 f"{sys.argv[1]} have {a.get(key)!r}: {sys.argv[3]}")
PY
}
