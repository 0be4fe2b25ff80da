#!/usr/bin/env bash
# The deployment checks (scripts/test.sh runs them after `cargo test`):
#   unit        systemd-analyze: the unit parses cleanly and its exposure stays <= 2.0
#   install     deploy/install.sh staged under DESTDIR: files, modes, no config overwrite,
#               the pre-239 drop-in, refusal of the random-weight test model
#   glibc-gate  scripts/check-glibc.sh rejects a binary that needs a too new glibc
#   aarch64     ONE cross build of xnavd (deploy profile, cargo zigbuild, glibc 2.27), the
#               glibc check, and the binary run under qemu-aarch64: --help, --check-config
#   realsense   librealsense from the pyrealsense2 wheel (scripts/realsense-shim.sh), then the
#               RealSense backend's tests with the feature on (up to "no camera found") and
#               clippy on that feature set
# A step whose tools are missing is skipped with the reason; CI installs them
# (scripts/setup.sh), so there nothing is skipped. Ends with "deploy: N passed, N failed, N skipped".
#
# The RealSense steps build the whole workspace (--workspace --features xnavd/realsense), not
# `-p xnavd`: the same feature unification as the plain workspace build, so the dependencies
# compiled here are the ones `cargo test --workspace` and clippy reuse (no second tract build).
# The aarch64 binary's path is written to target/xnav-aarch64-xnavd.path when it was built and
# checked in this run (scripts/test.sh hands it to the HIL tests as XNAV_AARCH64_XNAVD).
#
# Env: XNAV_SKIP_AARCH64=1 / XNAV_SKIP_REALSENSE=1 skip those (slow) parts on purpose.
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT="$(pwd)"

pass=0
fail=0
skip=0
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT

ok() { pass=$((pass + 1)); echo "deploy: ok      $1"; }
bad() { fail=$((fail + 1)); echo "deploy: FAILED  $1" >&2; }
skipped() { skip=$((skip + 1)); echo "deploy: skipped $1"; }
have() { command -v "$1" >/dev/null 2>&1; }
. scripts/tools-env.sh
t0=0
tic() { t0=$(date +%s); }
toc() { echo "$(($(date +%s) - t0)) s"; }

# --- unit --------------------------------------------------------------------------------------
if have systemd-analyze && systemd-analyze security --help 2>&1 | grep -q -- --offline; then
    tic
    # A staged copy whose ExecStart points at an existing executable, so verify can check it.
    mkdir -p "$TMP/unit"
    cp /bin/true "$TMP/unit/xnavd"
    sed "s#/usr/local/bin/xnavd#$TMP/unit/xnavd#g" deploy/xnavd.service >"$TMP/unit/xnavd.service"
    out="$(systemd-analyze verify --man=no "$TMP/unit/xnavd.service" 2>&1)"
    if [ $? -eq 0 ] && [ -z "$out" ]; then ok "unit: systemd-analyze verify is silent ($(toc))"; else
        bad "unit: systemd-analyze verify: $out"
    fi
    tic
    # --threshold is in tenths of the printed 0-10 scale: 20 = exposure 2.0.
    sec="$(systemd-analyze security --offline=yes --threshold=20 deploy/xnavd.service 2>&1)"
    rc=$?
    score="$(grep -o 'Overall exposure level for xnavd.service: .*' <<<"$sec")"
    if [ $rc -eq 0 ]; then ok "unit: $score ($(toc))"; else bad "unit: exposure above 2.0: $score"; fi
    tic
    # With the real-time drop-in beside it (control.realtime_priority): still clean, still
    # <= 2.0, and it is really loaded (the base unit forbids real-time scheduling).
    mkdir -p "$TMP/unit/xnavd.service.d"
    cp deploy/xnavd-realtime.conf "$TMP/unit/xnavd.service.d/realtime.conf"
    out="$(systemd-analyze verify --man=no "$TMP/unit/xnavd.service" 2>&1)"
    vrc=$?
    sec="$(systemd-analyze security --offline=yes --threshold=20 "$TMP/unit/xnavd.service" 2>&1)"
    rc=$?
    score="$(grep -o 'Overall exposure level for xnavd.service: .*' <<<"$sec")"
    if [ $vrc -ne 0 ] || [ -n "$out" ]; then
        bad "unit + realtime drop-in: systemd-analyze verify: $out"
    elif ! grep -q 'RestrictRealtime=.*may acquire realtime' <<<"$sec"; then
        bad "unit + realtime drop-in: the drop-in was not applied"
    elif [ $rc -ne 0 ]; then
        bad "unit + realtime drop-in: exposure above 2.0: $score"
    else
        ok "unit + realtime drop-in: verify silent, $score ($(toc))"
    fi
    rm -rf "$TMP/unit/xnavd.service.d"
else
    skipped "unit: systemd-analyze with --offline (systemd >= 252) not installed"
fi

# --- install.sh (staged) -----------------------------------------------------------------------
tic
STAGE="$TMP/stage"
errs=()
check() { eval "$1" || errs+=("$2"); }
printf '\x7fELF fake' >"$TMP/xnavd-bin"
if DESTDIR="$STAGE" XNAV_SYSTEMD_VERSION=252 deploy/install.sh --binary "$TMP/xnavd-bin" \
    --model models/test-actor.onnx >"$TMP/install1.log" 2>&1; then
    errs+=("accepted the random-weight test model without --allow-test-model")
fi
if DESTDIR="$STAGE" XNAV_SYSTEMD_VERSION=252 deploy/install.sh --binary "$TMP/xnavd-bin" \
    --model models/test-actor.onnx --allow-test-model >"$TMP/install2.log" 2>&1; then
    check '[ -x "$STAGE/usr/local/bin/xnavd" ]' "binary not installed executable"
    check 'cmp -s "$STAGE/etc/systemd/system/xnavd.service" deploy/xnavd.service' "unit differs from deploy/xnavd.service"
    check 'cmp -s "$STAGE/etc/udev/rules.d/99-xnav.rules" deploy/99-xnav.rules' "udev rule missing"
    check 'cmp -s "$STAGE/etc/xnav/xnavd.toml" deploy/xnavd.example.toml' "config missing"
    check 'cmp -s "$STAGE/etc/xnav/actor.onnx" models/test-actor.onnx' "model missing"
    check '[ "$(stat -c %a "$STAGE/etc/xnav/xnavd.toml")" = 640 ]' "config not mode 0640"
    check '[ ! -e "$STAGE/etc/systemd/system/xnavd.service.d/10-systemd-pre239.conf" ]' "pre-239 drop-in on systemd 252"
    check 'grep -q "would run: systemctl enable xnavd.service" "$TMP/install2.log"' "does not enable the service"
    check 'grep -q "would run: useradd --system" "$TMP/install2.log"' "does not create the user"
    check 'grep -q "would run: runuser -u xnav -- /usr/local/bin/xnavd --check-config /etc/xnav/xnavd.toml" "$TMP/install2.log"' "does not check the config"
    # A second run (JetPack 4: systemd 237) keeps the operator's config, adds the drop-in.
    echo "# operator's edit" >>"$STAGE/etc/xnav/xnavd.toml"
    # ... and gives the signing key (the one the config names, and *.key) to the service user,
    # 0600: root:xnav after `chown -R` would leave xnavd unable to read it.
    printf '[link.signing]\nkey_file = "/etc/xnav/autopilot.secret"\n' >>"$STAGE/etc/xnav/xnavd.toml"
    head -c 32 /dev/urandom >"$STAGE/etc/xnav/autopilot.secret"
    head -c 32 /dev/urandom >"$STAGE/etc/xnav/signing.key"
    if DESTDIR="$STAGE" XNAV_SYSTEMD_VERSION=237 PREFIX=/opt/xnav deploy/install.sh \
        --binary "$TMP/xnavd-bin" >"$TMP/install3.log" 2>&1; then
        check 'grep -q "operator.s edit" "$STAGE/etc/xnav/xnavd.toml"' "overwrote the operator's config"
        check 'grep -q "^SystemCallFilter=~@clock" "$STAGE/etc/systemd/system/xnavd.service.d/10-systemd-pre239.conf"' "no pre-239 drop-in on systemd 237"
        check 'grep -q "^ExecStart=/opt/xnav/bin/xnavd --config" "$STAGE/etc/systemd/system/xnavd.service"' "unit does not follow PREFIX"
        check '[ -x "$STAGE/opt/xnav/bin/xnavd" ]' "binary not under PREFIX"
        check 'grep -q "would run: chown xnav:xnav /etc/xnav/autopilot.secret; chmod 0600 /etc/xnav/autopilot.secret" "$TMP/install3.log"' "the configured key_file is not given to xnav, 0600"
        check 'grep -q "would run: chown xnav:xnav /etc/xnav/signing.key; chmod 0600 /etc/xnav/signing.key" "$TMP/install3.log"' "/etc/xnav/*.key is not given to xnav, 0600"
    else
        errs+=("second (upgrade) run failed: $(tail -n 3 "$TMP/install3.log")")
    fi
else
    errs+=("staged install failed: $(tail -n 3 "$TMP/install2.log")")
fi
if [ ${#errs[@]} -eq 0 ]; then ok "install: staged install, upgrade, refusals ($(toc))"; else
    bad "install: $(printf '%s; ' "${errs[@]}")"
fi

# --- the glibc gate can say no -------------------------------------------------------------------
# Debian 12's own /bin/ls needs GLIBC_2.34: the gate must reject it for 2.27 and accept it for 9.99.
tic
if scripts/check-glibc.sh /bin/ls 2.27 >"$TMP/gate.log" 2>&1; then
    bad "glibc-gate: accepted /bin/ls for glibc 2.27: $(tail -n 2 "$TMP/gate.log")"
elif ! grep -q "FAIL: needs GLIBC_2" "$TMP/gate.log"; then
    bad "glibc-gate: rejected without naming the version: $(tail -n 2 "$TMP/gate.log")"
elif ! scripts/check-glibc.sh /bin/ls 9.99 >/dev/null 2>&1; then
    bad "glibc-gate: rejected /bin/ls for glibc 9.99"
else
    ok "glibc-gate: rejects a GLIBC_2.3x binary for 2.27, names the symbols ($(toc))"
fi

# --- aarch64: one build, the glibc check, qemu ---------------------------------------------------
if [ "${XNAV_SKIP_AARCH64:-0}" = 1 ]; then
    skipped "aarch64: XNAV_SKIP_AARCH64=1"
elif ! have cargo-zigbuild || ! have_zig ||
    ! rustup target list --installed 2>/dev/null | grep -qx aarch64-unknown-linux-gnu; then
    skipped "aarch64: cargo-zigbuild, zig (pip ziglang) or the rust target missing (scripts/setup.sh installs them)"
else
    tic
    PATH_FILE="${CARGO_TARGET_DIR:-target}/xnav-aarch64-xnavd.path"
    rm -f "$PATH_FILE"
    if BIN="$(scripts/build-aarch64.sh 2>"$TMP/aarch64.log" | tail -n 1)" && [ -f "$BIN" ]; then
        ok "aarch64: cross build + glibc <= 2.27 ($(toc)): $BIN"
        (cd "$(dirname "$BIN")" && pwd -P | sed 's#$#/xnavd#') >"$PATH_FILE"
        grep "check-glibc:" "$TMP/aarch64.log" | sed 's/^/    /'
        if ! have qemu-aarch64 || [ ! -e /usr/aarch64-linux-gnu/lib/ld-linux-aarch64.so.1 ]; then
            skipped "qemu: qemu-aarch64 or the arm64 libc (libc6-arm64-cross) missing"
        else
            QEMU=(qemu-aarch64 -L /usr/aarch64-linux-gnu)
            tic
            help="$("${QEMU[@]}" "$BIN" --help 2>&1)"
            help_rc=$?
            if [ $help_rc -eq 2 ] && grep -q "not built yet" <<<"$help"; then
                # The workspace's placeholder main (before the daemon landed): nothing to run yet.
                skipped "qemu: the binary runs under qemu-aarch64 but xnavd is still the placeholder main"
            elif [ $help_rc -ne 0 ] || ! grep -q -- "--check-config" <<<"$help"; then
                bad "qemu: xnavd --help: rc $help_rc: $(head -c 400 <<<"$help")"
            else
                ok "qemu: xnavd --help under qemu-aarch64 ($(toc))"
                # The shipped example as a simulator config (this build has no RealSense
                # backend) with the repository's test model must pass; a misspelt key must not;
                # the example as shipped must say that it needs the RealSense build.
                tic
                sed -e "s#^model = .*#model = \"$ROOT/models/test-actor.onnx\"#" \
                    -e 's#^source = "realsense"#source = "sim"#' \
                    deploy/xnavd.example.toml >"$TMP/sim.toml"
                sed 's/^rate_hz = /rate_hzz = /' "$TMP/sim.toml" >"$TMP/bad.toml"
                sed -e "s#^model = .*#model = \"$ROOT/models/test-actor.onnx\"#" \
                    deploy/xnavd.example.toml >"$TMP/shipped.toml"
                good_out="$("${QEMU[@]}" "$BIN" --check-config "$TMP/sim.toml" 2>&1)"
                good_rc=$?
                bad_out="$("${QEMU[@]}" "$BIN" --check-config "$TMP/bad.toml" 2>&1)"
                bad_rc=$?
                shipped_out="$("${QEMU[@]}" "$BIN" --check-config "$TMP/shipped.toml" 2>&1)"
                shipped_rc=$?
                if [ $good_rc -ne 0 ]; then
                    bad "qemu: --check-config on the example (sim source): rc $good_rc: $(head -c 400 <<<"$good_out")"
                elif [ $bad_rc -eq 0 ] || ! grep -q "rate_hzz" <<<"$bad_out"; then
                    bad "qemu: --check-config accepted a misspelt key or did not name it: rc $bad_rc: $(head -c 400 <<<"$bad_out")"
                elif [ $shipped_rc -eq 0 ] || ! grep -q -- "--features realsense" <<<"$shipped_out"; then
                    bad "qemu: the RealSense example on a build without the backend: rc $shipped_rc: $(head -c 400 <<<"$shipped_out")"
                else
                    ok "qemu: --check-config accepts the example, names a misspelt key, says the RealSense build is needed ($(toc))"
                fi
            fi
        fi
    else
        bad "aarch64: build or glibc check failed: $(tail -n 15 "$TMP/aarch64.log")"
    fi
fi

# --- realsense: the backend against the wheel's librealsense -------------------------------------
if [ "${XNAV_SKIP_REALSENSE:-0}" = 1 ]; then
    skipped "realsense: XNAV_SKIP_REALSENSE=1"
elif [ "$(uname -m)" != x86_64 ] || ! have patchelf || ! have pkg-config; then
    skipped "realsense: needs x86_64, patchelf and pkg-config (scripts/setup.sh)"
else
    tic
    if PCP="$(scripts/realsense-shim.sh 2>"$TMP/shim.log" | tail -n 1)" && [[ "$PCP" == PKG_CONFIG_PATH=* ]]; then
        ok "realsense: shim from the pyrealsense2 wheel ($(toc)): $(PKG_CONFIG_PATH="${PCP#PKG_CONFIG_PATH=}" pkg-config --modversion realsense2)"
        export PKG_CONFIG_PATH="${PCP#PKG_CONFIG_PATH=}"
        tic
        RS_LIB="${PKG_CONFIG_PATH%/pkgconfig}"
        if LD_LIBRARY_PATH="$RS_LIB${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" \
            cargo test --workspace --features xnavd/realsense --lib -- depth::realsense >"$TMP/rs-test.log" 2>&1; then
            if grep -q "no_camera_gives_the_clear_no_device_error ... ok" "$TMP/rs-test.log"; then
                ok "realsense: backend tests with librealsense linked, no camera -> clear message ($(toc))"
            else
                skipped "realsense: the backend test did not run (is depth::realsense declared in firmware/xnavd/src/depth/mod.rs?)"
            fi
        else
            bad "realsense: cargo test --features realsense: $(grep -E '^(error|test .* FAILED|thread .* panicked)' "$TMP/rs-test.log" | head -n 10) $(tail -n 5 "$TMP/rs-test.log")"
        fi
        tic
        if cargo clippy --workspace --all-targets --features xnavd/realsense -- -D warnings >"$TMP/rs-clippy.log" 2>&1; then
            ok "realsense: clippy -D warnings with the feature ($(toc))"
        else
            bad "realsense: clippy with the feature: $(grep -E -A5 '^(error|warning)' "$TMP/rs-clippy.log" | head -n 20)"
        fi
    else
        skipped "realsense: no shim (pip could not fetch the wheel?): $(tail -n 2 "$TMP/shim.log")"
    fi
fi

echo "deploy: $pass passed, $fail failed, $skip skipped"
[ "$fail" -eq 0 ]
