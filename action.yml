# A reusable GitHub Action: gate a candidate policy with evagate. The candidate is untrusted input;
# the suite, its pinned predictor and any baseline must come from the base branch (docs/ci.md).
name: evagate gate
description: Gate an RL policy before deployment with evagate (EvA-RL); exit 0 PASS, 1 FAIL, 2 bad input, 3 runtime error.
branding:
  icon: shield
  color: green
inputs:
  candidate:
    description: Candidate bundle(s) to gate (NAME.ckpt), separated by spaces or newlines; several are ranked with `rank`.
    required: true
  suite:
    description: The assessment suite (YAML), from the trusted checkout; it should pin its predictor (gate.predictor).
    required: true
  predictor:
    description: The trusted predictor bundle, when the suite pins none (give predictor-sha256 with it).
    default: ""
  predictor-sha256:
    description: Content sha256 the predictor must have (evagate inspect --sha256).
    default: ""
  baseline:
    description: The deployed policy's bundle; FAIL unless the candidate's interval's lower end reaches its J_hat minus gate.baseline_margin.
    default: ""
  rank:
    description: '"true": rank several candidates by the interval''s lower end; PASS when the best passes.'
    default: "false"
  seed:
    description: PRNG seed of the assessment.
    default: "0"
  evagate:
    description: What pip installs (a requirement such as evagate==0.1.0, a path or a wheel).
    default: evagate
  pip-args:
    description: Extra arguments for pip install.
    default: ""
  python-version:
    description: Python to run evagate with.
    default: "3.11"
  report-name:
    description: Name of the uploaded report artifact.
    default: evagate-report
outputs:
  verdict:
    description: PASS or FAIL (empty when the gate stopped on an error).
    value: ${{ steps.gate.outputs.verdict }}
runs:
  using: composite
  steps:
    - uses: actions/setup-python@v5
      with:
        python-version: ${{ inputs.python-version }}
        cache: pip
    - name: cache evagate's compiled kernels
      uses: actions/cache@v4
      with:
        path: ~/.cache/evagate
        key: evagate-${{ runner.os }}-${{ inputs.python-version }}-${{ hashFiles(inputs.suite) }}
        restore-keys: evagate-${{ runner.os }}-${{ inputs.python-version }}-
    - name: install evagate
      shell: bash
      env:
        EVAGATE_SPEC: ${{ inputs.evagate }}
        PIP_ARGS: ${{ inputs.pip-args }}
      run: |
        # shellcheck disable=SC2086  # PIP_ARGS is a list of arguments
        python -m pip install $PIP_ARGS "$EVAGATE_SPEC"
        evagate --version
    - name: gate (exit 0 PASS, 1 FAIL, 2 bad input, 3 runtime error)
      id: gate
      shell: bash
      env:
        CANDIDATES: ${{ inputs.candidate }}
        SUITE: ${{ inputs.suite }}
        PREDICTOR: ${{ inputs.predictor }}
        PREDICTOR_SHA256: ${{ inputs.predictor-sha256 }}
        BASELINE: ${{ inputs.baseline }}
        RANK: ${{ inputs.rank }}
        SEED: ${{ inputs.seed }}
        REPORTS: ${{ runner.temp }}/evagate-report
      run: |
        # Inputs arrive as environment variables, never pasted into the script. Candidates are
        # separated by spaces or newlines, and follow `--`: an entry that starts with '-' is a path,
        # never an option of the gate.
        read -r -d '' -a candidates <<< "$CANDIDATES" || true
        args=(assess --suite "$SUITE")
        [ -n "$SEED" ] && args+=(--seed "$SEED")
        [ -n "$PREDICTOR" ] && args+=(--predictor "$PREDICTOR")
        [ -n "$PREDICTOR_SHA256" ] && args+=(--predictor-sha256 "$PREDICTOR_SHA256")
        [ -n "$BASELINE" ] && args+=(--baseline "$BASELINE")
        mkdir -p "$REPORTS"
        rm -f "$REPORTS/gate.json" "$REPORTS/gate.xml" "$REPORTS/gate.md"  # no earlier run's verdict survives
        case "$RANK" in  # "yes" or "True" must not quietly gate unranked (every candidate must pass)
          true) args+=(--rank) ;;
          false | "") ;;
          *) echo "evagate: error: the action's rank input: must be true or false, not '$RANK'" >&2; exit 2 ;;
        esac
        status=0
        evagate "${args[@]}" --json "$REPORTS/gate.json" --junit "$REPORTS/gate.xml" --markdown "$REPORTS/gate.md" \
          -- "${candidates[@]}" || status=$?
        verdict=$(python -c "import json, sys; print(json.load(open(sys.argv[1])).get('verdict', ''))" "$REPORTS/gate.json" 2>/dev/null || true)
        echo "verdict=$verdict" >> "${GITHUB_OUTPUT:-/dev/null}"
        exit "$status"
    - name: upload the reports
      if: always()
      uses: actions/upload-artifact@v4
      with:
        name: ${{ inputs.report-name }}
        path: ${{ runner.temp }}/evagate-report
    - name: publish the criteria as tests
      if: always()
      uses: mikepenz/action-junit-report@v4
      with:
        report_paths: ${{ runner.temp }}/evagate-report/gate.xml
        check_name: evagate gate
