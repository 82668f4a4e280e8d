#!/usr/bin/env bash
# Makes sure the toolchain rust-toolchain.toml pins is installed, before any cargo call of the scripts
# (rustup would otherwise try to fetch it inside that call). Idempotent, in this order:
#   1. already installed under its name: nothing to do;
#   2. rustup can fetch it: installed with clippy and rustfmt;
#   3. offline, but the installed stable toolchain is that exact release: it is made available under
#      the pinned name as a link to the stable one (`rustup toolchain link` refuses release names);
#   4. otherwise: exits 1 and says which release to install.
set -euo pipefail
cd "$(dirname "$0")/.."
want=$(sed -n 's/^channel = "\(.*\)"$/\1/p' rust-toolchain.toml)
home=${RUSTUP_HOME:-$HOME/.rustup}
host=$(rustc +stable -vV | sed -n 's/^host: //p')
if [ -e "$home/toolchains/$want-$host" ]; then
  echo "rust toolchain ready: $want"
  exit 0
fi
if timeout 600 rustup toolchain install "$want" --profile minimal --component clippy,rustfmt >/dev/null 2>&1; then
  echo "rust toolchain ready: $want installed"
  exit 0
fi
stable=$(rustc +stable --version 2>/dev/null | awk '{print $2}')
if [ "$stable" = "$want" ] && [ -d "$home/toolchains/stable-$host" ]; then
  ln -s "$home/toolchains/stable-$host" "$home/toolchains/$want-$host"
  echo "rust toolchain ready: $want (the installed stable toolchain, the same release)"
  exit 0
fi
echo "rust toolchain $want is not installed and could not be fetched (stable here: ${stable:-none});" \
  "install it with: rustup toolchain install $want --component clippy,rustfmt" >&2
exit 1
