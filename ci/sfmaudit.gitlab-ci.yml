# GitLab CI template: include it and set SFMAUDIT_MAP (and the other SFMAUDIT_* variables).
#
#   include:
#     - remote: https://<where you keep sfmaudit>/ci/sfmaudit.gitlab-ci.yml
#   variables:
#     SFMAUDIT_MAP: maps/site-a
#     SFMAUDIT_FAIL_ON: "leak>0.15,delta_leak>0.02"
#     SFMAUDIT_BASELINE: previous/sfmaudit-report/summary.json
#
# The job installs sfmaudit (SFMAUDIT_INSTALL: a pip requirement), scans the map, keeps the
# report as an artifact (junit.xml as the test report, so each camera shows in the merge
# request), prints the markdown summary into the log and fails the job on a leak.
sfmaudit:
  image: python:3.11-slim
  variables:
    PIP_CACHE_DIR: "$CI_PROJECT_DIR/.cache/pip"
    SFMAUDIT_INSTALL: sfmaudit
    SFMAUDIT_SIZE: "256"
    SFMAUDIT_REPORT: sfmaudit-report
    SFMAUDIT_ARTIFACT: sfmaudit-report
  cache:
    key: sfmaudit-pip
    paths: [.cache/pip]
  script:
    - python3 -m pip install "$SFMAUDIT_INSTALL"
    - >-
      code=0; sfmaudit scan "$SFMAUDIT_MAP" -o "$SFMAUDIT_REPORT" --size "$SFMAUDIT_SIZE"
      --markdown "$SFMAUDIT_REPORT.md" --artifact "$SFMAUDIT_ARTIFACT"
      ${SFMAUDIT_FAIL_ON:+--fail-on "$SFMAUDIT_FAIL_ON"}
      ${SFMAUDIT_BASELINE:+--baseline "$SFMAUDIT_BASELINE"}
      ${SFMAUDIT_MAX_CAMERAS:+--max-cameras "$SFMAUDIT_MAX_CAMERAS"}
      ${SFMAUDIT_TIME_BUDGET:+--time-budget "$SFMAUDIT_TIME_BUDGET"} || code=$?
    - cat "$SFMAUDIT_REPORT.md"
    - exit $code
  artifacts:
    when: always
    name: "$SFMAUDIT_ARTIFACT"
    paths: ["$SFMAUDIT_REPORT", "$SFMAUDIT_REPORT.md"]
    reports:
      junit: "$SFMAUDIT_REPORT/junit.xml"
