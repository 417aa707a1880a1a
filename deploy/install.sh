#!/usr/bin/env bash
# Install ArborSeg on a companion computer (see docs/deploy.md).
#
#   sudo deploy/install.sh [--extras oakd,kinect] [--enable PROFILE]...
#   deploy/install.sh --root DIR --no-venv     stage everything under DIR (no systemctl, no users)
#   sudo deploy/install.sh --uninstall         remove exactly what the install put there
#
# Every installed file and created directory is listed in /opt/arborseg/install-manifest.txt
# (with its sha256), so a second run changes nothing and --uninstall removes only our files.
# Config files under /etc/arborseg that an admin edited are kept, never overwritten or removed.
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
ROOT=""
EXTRAS=""
VENV=1
UNINSTALL=0
PYTHON=${PYTHON:-python3}
WHEELHOUSE=""
MODEL="$REPO/models/default"
ENABLE=()

usage() {
    cat <<EOF
usage: $0 [options]
  --root DIR        stage under DIR instead of / (no systemctl, udevadm or user creation)
  --extras LIST     pip extras to install, comma-separated: oakd, kinect (default: none)
  --no-venv         skip the venv (/opt/arborseg/venv); for staging and tests
  --python PY       interpreter for the venv (default: python3, needs >= 3.11)
  --wheelhouse DIR  install offline from wheels in DIR (pip --no-index --find-links DIR)
  --model DIR       model bundle to install (default: models/default of this checkout)
  --enable PROFILE  enable and start arborseg-edge@PROFILE (repeatable; not with --root)
  --uninstall       remove everything a previous install put there
  -h, --help        this text
EOF
}

die() { echo "install.sh: error: $*" >&2; exit 2; }
say() { echo "install.sh: $*"; }

while [ $# -gt 0 ]; do
    case "$1" in
        --root) [ $# -ge 2 ] || die "--root needs a directory"; ROOT=$(realpath -m "$2"); shift 2 ;;
        --extras) [ $# -ge 2 ] || die "--extras needs a list"; EXTRAS="$2"; shift 2 ;;
        --no-venv) VENV=0; shift ;;
        --python) [ $# -ge 2 ] || die "--python needs an interpreter"; PYTHON="$2"; shift 2 ;;
        --wheelhouse) [ $# -ge 2 ] || die "--wheelhouse needs a directory"; WHEELHOUSE=$(realpath "$2"); shift 2 ;;
        --model) [ $# -ge 2 ] || die "--model needs a directory"; MODEL="$2"; shift 2 ;;
        --enable) [ $# -ge 2 ] || die "--enable needs a profile name"; ENABLE+=("$2"); shift 2 ;;
        --uninstall) UNINSTALL=1; shift ;;
        -h|--help) usage; exit 0 ;;
        *) usage >&2; die "unknown option '$1'" ;;
    esac
done

for e in ${EXTRAS//,/ }; do
    case "$e" in oakd|kinect) ;; *) die "--extras: unknown extra '$e' (known: oakd, kinect)" ;; esac
done
if [ -z "$ROOT" ] && [ "$(id -u)" != 0 ]; then
    die "installing into / needs root (sudo $0 ...), or stage with --root DIR"
fi
if [ -n "$ROOT" ] && [ ${#ENABLE[@]} -gt 0 ]; then
    die "--enable starts services; it cannot be combined with --root"
fi

# Installed paths (absolute, as on the target); $ROOT is prepended when writing.
OPT=/opt/arborseg
ETC=/etc/arborseg
UNITS=/etc/systemd/system
UDEV=/etc/udev/rules.d
SYSUSERS=/usr/lib/sysusers.d
MANIFEST=$OPT/install-manifest.txt
LINK=/usr/local/bin/arborseg

live() { [ -z "$ROOT" ]; }
sha() { sha256sum "$1" | cut -d' ' -f1; }

# -- manifest: "file SHA PATH", "dir PATH", "tree PATH", "link PATH", "user NAME" -----------
declare -A OLD_SHA=()
OLD_DIRS=()
OLD_EXTRA=()
if [ -f "$ROOT$MANIFEST" ]; then
    while read -r kind a b; do
        case "$kind" in
            file) OLD_SHA["$b"]="$a" ;;
            dir) OLD_DIRS+=("$a") ;;
            tree|link|user) OLD_EXTRA+=("$kind $a") ;;
        esac
    done < "$ROOT$MANIFEST"
fi
NEW=()
CHANGED=0

note() { NEW+=("$*"); }

make_dir() {  # create a directory (and parents) and remember the ones we created
    local d="$1" missing=() p="$1"
    while [ "$p" != "/" ] && [ ! -d "$ROOT$p" ]; do missing+=("$p"); p=$(dirname "$p"); done
    for ((i=${#missing[@]}-1; i>=0; i--)); do
        mkdir -m 0755 "$ROOT${missing[$i]}"
        note "dir ${missing[$i]}"
    done
}

# install_file SRC DST MODE [config]: copy unless identical; a config file an admin changed
# since we installed it is kept, the shipped version goes next to it as DST.dist.
install_file() {
    local src="$1" dst="$2" mode="$3" kind="${4:-}" target="$ROOT$2"
    make_dir "$(dirname "$dst")"
    local want; want=$(sha "$src")
    if [ -f "$target" ]; then
        local have; have=$(sha "$target")
        if [ "$have" = "$want" ]; then
            [ "$(stat -c %a "$target")" = "$mode" ] || chmod "$mode" "$target"
            note "file $want $dst"
            return
        fi
        if [ "$kind" = config ] && [ "${OLD_SHA[$dst]:-}" != "$have" ]; then
            # not the file we installed: an admin's; keep it (and our record of it, if any)
            [ -n "${OLD_SHA[$dst]:-}" ] && note "file ${OLD_SHA[$dst]} $dst"
            note "file $want $dst.dist"
            if [ -f "$target.dist" ] && [ "$(sha "$target.dist")" = "$want" ]; then return; fi
            say "kept $dst (changed locally); the shipped version is $dst.dist"
            install -m "$mode" "$src" "$target.dist"
            CHANGED=1
            return
        fi
    fi
    install -m "$mode" "$src" "$target"
    say "installed $dst"
    note "file $want $dst"
    CHANGED=1
}

# -- uninstall -------------------------------------------------------------------------
if [ "$UNINSTALL" = 1 ]; then
    [ -f "$ROOT$MANIFEST" ] || die "$ROOT$MANIFEST: no manifest, nothing installed here to remove"
    if live && command -v systemctl >/dev/null; then
        systemctl disable --now 'arborseg-edge@*.service' arborseg-groundstation.service 2>/dev/null || true
        for unit in $(systemctl list-units --all --plain --no-legend 'arborseg-edge@*' | cut -d' ' -f1); do
            systemctl disable --now "$unit" || true
        done
    fi
    while read -r kind a b; do
        case "$kind" in
            file)
                if [ ! -e "$ROOT$b" ]; then continue; fi
                if [ "$(sha "$ROOT$b")" = "$a" ]; then rm -f "$ROOT$b"; say "removed $b"
                else say "kept $b (changed since it was installed)"; fi ;;
            link) if [ -L "$ROOT$a" ]; then rm -f "$ROOT$a"; say "removed $a"; fi ;;
            tree) if [ -d "$ROOT$a" ]; then rm -rf "$ROOT$a"; say "removed $a/"; fi ;;
            user) if live && id "$a" >/dev/null 2>&1; then userdel "$a" && say "removed user $a"; fi ;;
        esac
    done < "$ROOT$MANIFEST"
    rm -f "$ROOT$MANIFEST"
    # directories we created, deepest first, only when empty (recordings are data: kept)
    if [ ${#OLD_DIRS[@]} -gt 0 ]; then
        printf '%s\n' "${OLD_DIRS[@]}" | sort -r | while read -r d; do rmdir "$ROOT$d" 2>/dev/null || true; done
    fi
    if live && command -v systemctl >/dev/null; then systemctl daemon-reload || true; fi
    if live && command -v udevadm >/dev/null; then udevadm control --reload || true; fi
    say "uninstalled"
    exit 0
fi

# -- install ---------------------------------------------------------------------------
# The manifest is written on every exit, so a step that fails half-way (pip without network)
# still leaves a record that --uninstall can undo. Written only when it changes, so a second
# run leaves the tree untouched.
write_manifest() {
    [ -d "$ROOT$OPT" ] || return 0
    local tmp; tmp=$(mktemp)
    printf '%s\n' "${NEW[@]}" | sort -u > "$tmp"
    if [ ! -f "$ROOT$MANIFEST" ] || ! cmp -s "$tmp" "$ROOT$MANIFEST"; then
        install -m 644 "$tmp" "$ROOT$MANIFEST"
        CHANGED=1
    fi
    rm -f "$tmp"
}
trap write_manifest EXIT
[ -z "$ROOT" ] || mkdir -p "$ROOT"
for d in "${OLD_DIRS[@]}"; do note "dir $d"; done
make_dir "$OPT"
for p in oakd-drone kinect-pole replay; do
    install_file "$REPO/deploy/profiles/$p.toml" "$ETC/$p.toml" 644 config
done
install_file "$REPO/deploy/groundstation.env" "$ETC/groundstation.env" 644 config
install_file "$REPO/systemd/arborseg-edge@.service" "$UNITS/arborseg-edge@.service" 644
install_file "$REPO/systemd/arborseg-groundstation.service" "$UNITS/arborseg-groundstation.service" 644
install_file "$REPO/deploy/udev/60-arborseg.rules" "$UDEV/60-arborseg.rules" 644
install_file "$REPO/deploy/sysusers/arborseg.conf" "$SYSUSERS/arborseg.conf" 644

if [ -f "$MODEL/model.json" ]; then
    while IFS= read -r -d '' f; do
        install_file "$f" "$OPT/models/default/${f#"$MODEL"/}" 644
    done < <(find "$MODEL" -type f -print0 | sort -z)
else
    say "no model bundle at $MODEL (model.json missing): skipped; install one later with --model DIR"
fi

for e in "${OLD_EXTRA[@]}"; do note "$e"; done  # the venv, link and user of an earlier run
if [ "$VENV" = 1 ]; then
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
        || die "$PYTHON is older than 3.11 (choose another with --python)"
    pipargs=(--disable-pip-version-check -q)
    [ -n "$WHEELHOUSE" ] && pipargs+=(--no-index --find-links "$WHEELHOUSE")
    printf '%s\n' "${NEW[@]}" | grep -qx "tree $OPT/venv" || note "tree $OPT/venv"
    if [ ! -x "$ROOT$OPT/venv/bin/python" ]; then
        "$PYTHON" -m venv "$ROOT$OPT/venv"
        # a fresh venv's setuptools may be too old for pyproject metadata (PEP 639 license)
        "$ROOT$OPT/venv/bin/python" -m pip install "${pipargs[@]}" --upgrade "pip>=24" "setuptools>=68" wheel
        say "created $OPT/venv"
        CHANGED=1
    fi
    spec="$REPO"
    [ -n "$EXTRAS" ] && spec="$REPO[$EXTRAS]"
    # pip is itself idempotent: an unchanged checkout reinstalls nothing it already has.
    "$ROOT$OPT/venv/bin/python" -m pip install "${pipargs[@]}" "$spec"
    say "venv $OPT/venv holds arborseg${EXTRAS:+ with extras $EXTRAS}"
    if [ ! -L "$ROOT$LINK" ]; then
        make_dir "$(dirname "$LINK")"
        ln -s "$OPT/venv/bin/arborseg" "$ROOT$LINK"
        CHANGED=1
    fi
    printf '%s\n' "${NEW[@]}" | grep -qx "link $LINK" || note "link $LINK"
else
    say "venv skipped (--no-venv)"
fi

if live; then
    if ! id arborseg >/dev/null 2>&1; then
        systemd-sysusers "$SYSUSERS/arborseg.conf"
        note "user arborseg"
        say "created user arborseg (groups plugdev, dialout)"
    else
        systemd-sysusers "$SYSUSERS/arborseg.conf"  # adds missing group memberships only
    fi
    udevadm control --reload && udevadm trigger --subsystem-match=usb --action=change || true
    systemctl daemon-reload
fi

write_manifest

if live; then
    for p in "${ENABLE[@]}"; do
        [ -f "$ETC/$p.toml" ] || die "--enable $p: $ETC/$p.toml does not exist"
        systemctl enable --now "arborseg-edge@$p.service"
        say "enabled arborseg-edge@$p"
    done
fi
if [ "$CHANGED" = 0 ]; then say "nothing to do: already installed${ROOT:+ under $ROOT}"; else say "done${ROOT:+ (staged under $ROOT)}"; fi
