# Sourced by the scripts that run `tjy` (train_models.sh, bench_segment.sh): sets $TJY to
# TJY_BIN, a tjy binary already built from this tree (e.g. the `ci` profile's, the same
# code without link-time optimisation), or else builds the release binary.
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/tjyroad/target}"
if [ -n "${TJY_BIN:-}" ]; then
    TJY="$TJY_BIN"
else
    cargo build --release -p tjy
    TJY="$CARGO_TARGET_DIR/release/tjy"
fi
