#!/usr/bin/env bash
# Mutation testing of the modules whose numbers matter (docs/testing.md, "Mutation testing"; issue 18). Not part of CI.
#
# Sets up .venv with the test and mutation extras (mutmut, configured in pyproject.toml's
# [tool.mutmut]), runs mutmut on the scope below, one mutant at a time (MUTMUT_CHILDREN, default 1),
# then prints the verdicts and the score per module. Resumable: mutmut keeps its verdicts in mutants/;
# a rerun tests only the mutants of the scope that have none yet (mutmut would retest every mutant
# named on its command line, so the script names only those). Arguments replace the scope, e.g.
#   scripts/mutation.sh "evade.physics.atmosphere.*"
# Delete mutants/ to start afresh; MUTATION_REPORT_ONLY=1 only prints the last verdicts.
# MUTATION_SAMPLE=F tests a seeded sample (MUTATION_SAMPLE_SEED, default 0) of each function's
# mutants, the first ceil(F x n) of a shuffle of its n mutants, instead of all of them (a first run
# then generates the mutants and tests none). Measured run time: docs/testing.md.
set -euo pipefail
cd "$(dirname "$0")/.."
# MUTATION_NO_SETUP=1 skips the (idempotent) setup, e.g. while another job uses the same .venv.
[ -n "${MUTATION_NO_SETUP:-}" ] || EXTRAS="test,mutation${EXTRAS:+,$EXTRAS}" bash scripts/setup.sh
export OMP_NUM_THREADS=1
# One XLA host device per core, as `import evade` asks for: mutmut's fork server imports jax before
# evade, so evade leaves the device count alone and shard_batch would never split a batch. Not
# `nproc`: it answers OMP_NUM_THREADS (1, above), and a run with one device let the sharding mutants live.
export XLA_FLAGS="${XLA_FLAGS:-} --xla_force_host_platform_device_count=$(getconf _NPROCESSORS_ONLN)"
# A compile cache of its own, keyed by the HLO, so safe across mutants (a mutant's program differs).
export EVADE_JAX_CACHE="${EVADE_JAX_CACHE:-${TMPDIR:-/tmp}/evade-mutation-jax}"
CHILDREN="${MUTMUT_CHILDREN:-1}"

SCOPE=(
    # physics: every function
    "evade.physics.*"
    # engagement: the scenario's calibration, the dynamics, the objective (outcome: verdict, R_f,
    # ranking) and the simulator (stepping, batching, termination, outcome), each whole
    "evade.engagement.scenario.*"
    "evade.engagement.dynamics.*"
    "evade.engagement.outcome.*"
    "evade.engagement.simulate.*"
    # environment: the reward (R_f / margin, R_pe) and the observation
    "evade.environment.env.x__observation__mutmut_*"
    "evade.environment.env.x_observation__mutmut_*"
    "evade.environment.env.x_final_reward__mutmut_*"
    "evade.environment.env.x_terminal_reward__mutmut_*"
    "evade.environment.env.x_los_angle_rate_radps__mutmut_*"
    # learners: PPO's loss (clipped surrogate, value loss, entropy), its diagnostics, GAE, the Gaussian
    # log-probability and entropy, the Polyak update (SAC/DDPG), the ES acceptance rule
    "evade.learners.ppo.x_approx_kl__mutmut_*"
    "evade.learners.ppo.x_clip_fraction__mutmut_*"
    "evade.learners.ppo.xǁPPOǁadvantages__mutmut_*"
    "evade.learners.ppo.xǁPPOǁloss__mutmut_*"
    "evade.learners.networks.x_gaussian_log_prob__mutmut_*"
    "evade.learners.networks.x_gaussian_entropy__mutmut_*"
    "evade.learners.offpolicy.x_polyak__mutmut_*"
    "evade.learners.es.x_accept__mutmut_*"
)
[ "$#" -gt 0 ] && SCOPE=("$@")

# The mutants still to test: the scope's patterns on a first run, else the scope's mutants without a
# verdict (those of functions that no selected test reaches are left to the report as "not checked").
todo() {
    .venv/bin/python - "$@" <<'EOF'
import collections, fnmatch, glob, json, math, os, random, sys
patterns = sys.argv[1:]
sample = float(os.environ.get("MUTATION_SAMPLE") or 1.0)
if not 0.0 < sample <= 1.0:
    sys.exit(f"MUTATION_SAMPLE must be a fraction in (0, 1], got {sample}")
metas = glob.glob("mutants/**/*.py.meta", recursive=True)
if not metas:  # a first run: mutmut generates the mutants (and tests those named)
    print("\n".join(patterns) if sample == 1.0 else "evade.no_mutant_has_this_name")
    sys.exit()
stats = "mutants/mutmut-stats.json"
covered = json.load(open(stats))["tests_by_mangled_function_name"] if os.path.exists(stats) else None
by_function = collections.defaultdict(dict)
for meta in sorted(metas):
    for name, code in json.load(open(meta))["exit_code_by_key"].items():
        if any(fnmatch.fnmatchcase(name, p) for p in patterns):
            by_function[name.rsplit("__mutmut_", 1)[0]][name] = code
for function, codes in sorted(by_function.items()):
    names = sorted(codes)
    random.Random(f"{os.environ.get('MUTATION_SAMPLE_SEED', '0')}:{function}").shuffle(names)
    for name in names[:math.ceil(sample * len(names))]:
        # without stats (a first run, or deleted) mutmut finds the covering tests itself
        if codes[name] is None and (covered is None or covered.get(function)):
            print(name)
EOF
}

# MUTATION_REPORT_ONLY=1 prints the verdicts of the last run without testing anything.
echo "mutation run started $(date -u '+%F %T') UTC"
t0=$(date +%s)
for pass in 1 2 3; do
    [ -n "${MUTATION_REPORT_ONLY:-}" ] && break
    mapfile -t names < <(todo "${SCOPE[@]}")
    [ "${#names[@]}" -eq 0 ] && break
    echo "pass $pass: ${#names[@]} name(s) or pattern(s)"
    .venv/bin/mutmut run --max-children "$CHILDREN" "${names[@]}" || echo "mutmut exited with $?"
done
echo "mutation run ended $(date -u '+%F %T') UTC: $(( $(date +%s) - t0 )) s"

# Verdicts and score per module (score = (killed + timeout) / mutants tested).
.venv/bin/python - "${SCOPE[@]}" <<'EOF'
import collections, fnmatch, glob, json, sys
from mutmut.stats import status_by_exit_code
patterns = sys.argv[1:]
by_module = collections.defaultdict(collections.Counter)
for meta in sorted(glob.glob("mutants/**/*.py.meta", recursive=True)):
    for name, code in json.load(open(meta))["exit_code_by_key"].items():
        if any(fnmatch.fnmatchcase(name, p) for p in patterns):
            by_module[name.rsplit(".", 1)[0]][status_by_exit_code[code]] += 1
cols = ["killed", "timeout", "survived", "suspicious", "no tests", "segfault", "not checked"]
print(f"{'module':34}{'mutants':>8}" + "".join(f"{c:>12}" for c in cols) + f"{'score':>8}")
total = collections.Counter()
def row(label, c):
    tested = sum(v for k, v in c.items() if k not in ("not checked", "skipped"))
    score = f"{100 * (c['killed'] + c['timeout']) / tested:.1f}%" if tested else "-"
    print(f"{label:34}{sum(c.values()):>8}" + "".join(f"{c[k]:>12}" for k in cols) + f"{score:>8}")
for module, c in sorted(by_module.items()):
    row(module, c)
    total.update(c)
row("all", total)
# With a sample (MUTATION_SAMPLE), the scope's score estimated from it: each function's share of
# killed among its tested mutants, weighted by its number of mutants.
by_function = collections.defaultdict(collections.Counter)
for meta in sorted(glob.glob("mutants/**/*.py.meta", recursive=True)):
    for name, code in json.load(open(meta))["exit_code_by_key"].items():
        if any(fnmatch.fnmatchcase(name, p) for p in patterns):
            by_function[name.rsplit("__mutmut_", 1)[0]][status_by_exit_code[code]] += 1
weight = killed = 0.0
for c in by_function.values():
    tested = sum(v for k, v in c.items() if k not in ("not checked", "skipped"))
    if tested:
        weight += sum(c.values())
        killed += sum(c.values()) * (c["killed"] + c["timeout"]) / tested
if total["not checked"] and weight:
    print(f"estimated over the scope (per function, weighted by its mutants): {100 * killed / weight:.1f}% "
          f"({sum(1 for c in by_function.values() if sum(c.values()) > c['not checked'] + c['skipped'])} "
          f"of {len(by_function)} functions tested)")
others = sorted(set().union(*by_module.values()) - set(cols)) if by_module else []
if others:
    print("other verdicts:", others)
EOF
echo "surviving and other non-killed mutants: .venv/bin/mutmut results; one of them: .venv/bin/mutmut show NAME"
