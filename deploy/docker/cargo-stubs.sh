#!/usr/bin/env bash
# Placeholder sources for the dependency-only layer of the Rust builder stage.
#
#   cargo-stubs.sh create CRATE_DIR[:lib][,bin] ...   # before `cargo build` of the dependencies
#   cargo-stubs.sh remove                              # after it, before the real sources are copied
#
# Docker caches the `cargo build` that follows `create` for as long as Cargo.toml, Cargo.lock, the
# build scripts and proto/ are unchanged, so a source edit recompiles only the workspace crates.
# Cargo refuses a manifest whose targets have no source file, so this creates, for each crate:
#   - src/lib.rs (":lib") and/or src/main.rs (":bin"), unless present;
#   - a file for every explicitly declared [lib], [[bin]], [[test]], [[bench]] and [[example]]
#     table, at its `path` or at Cargo's default path for it (auto-discovered targets such as
#     src/bin/*.rs need nothing: absent, they are simply not built in the dependency layer).
# Every file it creates is listed in $STUB_LIST and deleted again by `remove`, so no placeholder
# can survive next to the real sources.
set -euo pipefail

STUB_LIST="${STUB_LIST:-/tmp/cargo-stubs.list}"

# Prints the source paths of the explicit targets of one manifest, relative to its crate.
declared_targets() {
    awk '
        function unquote(v) { sub(/^[^=]*=[ \t]*/, "", v); sub(/[ \t]*(#.*)?$/, "", v); gsub(/^["\x27]|["\x27]$/, "", v); return v }
        function flush() {
            if (kind == "") return
            p = path
            if (p == "") {
                if (kind == "lib") p = "src/lib.rs"
                else if (kind == "bin" && name == pkg) p = "src/main.rs"
                else if (kind == "bin") p = "src/bin/" name ".rs"
                else if (kind == "test") p = "tests/" name ".rs"
                else if (kind == "bench") p = "benches/" name ".rs"
                else if (kind == "example") p = "examples/" name ".rs"
            }
            print kind "\t" p
            kind = ""; name = ""; path = ""
        }
        /^[ \t]*\[\[(bin|test|bench|example)\]\]/ { flush(); kind = $0; gsub(/[][ \t]/, "", kind); section = "target"; next }
        /^[ \t]*\[lib\]/ { flush(); kind = "lib"; section = "target"; next }
        /^[ \t]*\[package\]/ { flush(); section = "package"; next }
        /^[ \t]*\[/ { flush(); section = ""; next }
        section == "package" && /^[ \t]*name[ \t]*=/ { pkg = unquote($0) }
        section == "target" && /^[ \t]*name[ \t]*=/ { name = unquote($0) }
        section == "target" && /^[ \t]*path[ \t]*=/ { path = unquote($0) }
        END { flush() }
    ' "$1"
}

stub() { # stub FILE KIND
    local file="$1" kind="$2"
    [[ -e "$file" ]] && return 0
    mkdir -p "$(dirname "$file")"
    if [[ "$kind" == lib ]]; then
        printf '// dependency-layer placeholder\n' >"$file"
    else
        printf '// dependency-layer placeholder\nfn main() {}\n' >"$file"
    fi
    printf '%s\n' "$file" >>"$STUB_LIST"
}

create() {
    local spec crate kinds kind path
    : >"$STUB_LIST"
    for spec in "$@"; do
        crate="${spec%%:*}"
        kinds="lib"
        [[ "$spec" == *:* ]] && kinds="${spec#*:}"
        [[ -f "$crate/Cargo.toml" ]] || { echo "cargo-stubs: no $crate/Cargo.toml" >&2; exit 1; }
        for kind in ${kinds//,/ }; do
            case "$kind" in
                lib) stub "$crate/src/lib.rs" lib ;;
                bin) stub "$crate/src/main.rs" bin ;;
                *) echo "cargo-stubs: unknown kind '$kind' in '$spec' (lib, bin)" >&2; exit 1 ;;
            esac
        done
        while IFS=$'\t' read -r kind path; do
            stub "$crate/$path" "$kind"
        done < <(declared_targets "$crate/Cargo.toml")
    done
    echo "cargo-stubs: created $(wc -l <"$STUB_LIST") placeholder file(s)"
}

remove() {
    [[ -f "$STUB_LIST" ]] || return 0
    xargs -r rm -f -- <"$STUB_LIST"
    rm -f "$STUB_LIST"
}

case "${1:-}" in
    create) shift; create "$@" ;;
    remove) remove ;;
    *) echo "usage: $0 create CRATE_DIR[:lib][,bin]... | remove" >&2; exit 2 ;;
esac
