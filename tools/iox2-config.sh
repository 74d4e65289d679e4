#!/usr/bin/env bash
# Writes config/iceoryx2.toml in the current directory so that the iceoryx2 CLI (`iox2`, run from
# this directory) sees the osl-rt stack PREFIX: osl-rt gives every stack its own iceoryx2 root
# directory under the system temporary directory and its own file prefix (shared/ipc, stack_config).
#   usage: tools/iox2-config.sh [PREFIX]    (default: osl, the prefix of rt-config/sim.toml)
set -euo pipefail
prefix="${1:-osl}"
tmp="${TMPDIR:-/tmp}"
mkdir -p config
cat > config/iceoryx2.toml <<TOML
[global]
root-path = "${tmp%/}/osl-rt/${prefix}/"
prefix = "${prefix}_"
TOML
echo "wrote config/iceoryx2.toml for stack prefix ${prefix}"
