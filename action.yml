name: sfmaudit
description: >-
  Audit a Structure-from-Motion map before release: attack it at its cameras, score how much of
  the scene leaks, gate the job, write a step summary and upload the HTML report.
branding:
  icon: eye-off
  color: red
inputs:
  map:
    description: The map to audit (COLMAP project folder, archive or URL).
    required: true
  fail-on:
    description: Gate thresholds (e.g. "leak>0.15,delta_leak>0.02"); empty for the defaults.
    default: ""
  baseline:
    description: The previous release's summary.json (gate on the change with delta_ thresholds).
    default: ""
  size:
    description: Short side of the scored images.
    default: "256"
  max-cameras:
    description: Scan this many cameras spread over the map (empty for all).
    default: ""
  time-budget:
    description: Scan cameras until this is spent (e.g. 10m; empty for no budget).
    default: ""
  report:
    description: The report folder to write.
    default: sfmaudit-report
  artifact:
    description: The name the report folder is uploaded as.
    default: sfmaudit-report
  python-version:
    description: Python to run sfmaudit with.
    default: "3.11"
outputs:
  verdict:
    description: leak, pass or unscored.
    value: ${{ steps.scan.outputs.verdict }}
  exit-code:
    description: sfmaudit's exit code (0 pass, 1 leak, 2 input error).
    value: ${{ steps.scan.outputs.exit-code }}
runs:
  using: composite
  steps:
    - uses: actions/setup-python@v5
      with:
        python-version: ${{ inputs.python-version }}
        cache: pip
        cache-dependency-path: ${{ github.action_path }}/pyproject.toml
    - name: Install sfmaudit
      id: install
      shell: bash
      run: python -m pip install "$GITHUB_ACTION_PATH"
    - name: Scan the map
      id: scan
      shell: bash
      env:
        SFMAUDIT_MAP: ${{ inputs.map }}
        SFMAUDIT_FAIL_ON: ${{ inputs.fail-on }}
        SFMAUDIT_BASELINE: ${{ inputs.baseline }}
        SFMAUDIT_SIZE: ${{ inputs.size }}
        SFMAUDIT_MAX_CAMERAS: ${{ inputs.max-cameras }}
        SFMAUDIT_TIME_BUDGET: ${{ inputs.time-budget }}
        SFMAUDIT_REPORT: ${{ inputs.report }}
        SFMAUDIT_ARTIFACT: ${{ inputs.artifact }}
      run: bash "$GITHUB_ACTION_PATH/ci/scan.sh"
    - name: Upload the report
      if: always()
      uses: actions/upload-artifact@v4
      with:
        name: ${{ inputs.artifact }}
        path: ${{ inputs.report }}
    - name: Gate
      shell: bash
      env:
        SFMAUDIT_EXIT: ${{ steps.scan.outputs.exit-code }}
      run: exit "${SFMAUDIT_EXIT:-2}"
