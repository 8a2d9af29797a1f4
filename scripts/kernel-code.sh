#!/usr/bin/env bash
# kernel-code.sh BIN [PATTERN]: for each function of BIN whose symbol matches PATTERN (default:
# the exact kernel's band sweeps, sweep_avx2), its instruction count, a digest of its
# disassembly with addresses taken out, and its start modulo 64. Two builds whose lines are
# equal run the same machine code at the same place across cache lines (docs/performance.md,
# "The kernel's code pinned"); compare them after any change, with `diff`.
set -euo pipefail
[ $# -ge 1 ] || { echo "usage: $0 BIN [PATTERN]" >&2; exit 2; }
bin=$1; pat=${2:-sweep_avx2}
command -v objdump >/dev/null || { echo "$0: objdump (binutils) is needed" >&2; exit 2; }
for sym in $(nm "$bin" | awk -v p="$pat" '$3 ~ p {print $3}'); do
  addr=$(nm "$bin" | awk -v s="$sym" '$3 == s {print $1}')
  body=$(objdump -d --no-show-raw-insn --disassemble="$sym" "$bin" | sed -n '/>:$/,$p' | tail -n +2 \
    | sed -E 's/^ *[0-9a-f]+:\s*//; s/[0-9a-f]+ <[^>]*>/ADDR/g; s/# [0-9a-f]+ <[^>]*>//; s/0x[0-9a-f]+\(%rip\)/RIP/g')
  echo "$(grep -c . <<<"$body") $(md5sum <<<"$body" | cut -c1-12) $((16#$addr % 64))"
done | sort -n
