"""junit.xml: one test suite per variant, one test case per camera."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

from .metrics import IMAGE, of_kind
from .plots import fmt

# Characters XML 1.0 cannot hold at all, even escaped.
_XML_BAD = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ud800-\udfff\ufffe\uffff]")


# ---------------------------------------------------------------- junit.xml


def _xml_text(text: object) -> str:
    """Text XML 1.0 can carry: impossible characters become U+FFFD."""
    return _XML_BAD.sub("\ufffd", str(text))


def _suite(
    parent: ET.Element, name: str, record: dict, classname: str
) -> tuple[int, int, int, int]:
    """One <testsuite> for a variant; returns (tests, failures, skipped, errors)."""
    suite = ET.SubElement(parent, "testsuite", name=_xml_text(name))
    props = ET.SubElement(suite, "properties")
    for key in ("attack", "variant", "visibility", "verdict"):
        ET.SubElement(props, "property", name=key, value=_xml_text(record[key]))
    failures = skipped = errors = 0
    total_time = 0.0
    for cam in record["cameras"]:
        seconds = sum(cam["timing_s"].values())
        total_time += seconds
        case = ET.SubElement(
            suite,
            "testcase",
            classname=_xml_text(classname),
            name=_xml_text(cam["name"]),
            time=f"{seconds:.3f}",
        )
        if not cam["scored"]:
            skipped += 1
            ET.SubElement(case, "skipped", message=_xml_text(cam["note"] or "not scored"))
        elif cam["gate_failures"]:
            failures += 1
            fail = ET.SubElement(
                case, "failure", type="leak", message=_xml_text("; ".join(cam["gate_failures"]))
            )
            shown = [
                " ".join([m.heading, fmt(cam["scores"].get(m.name), 4), m.unit]).rstrip()
                for m in of_kind(IMAGE)
            ]
            fail.text = _xml_text(f"{cam['name']}: {', '.join(shown)}")
    # The aggregate gate decides the exit code; it gets its own case so CI shows why.
    case = ET.SubElement(suite, "testcase", classname=_xml_text(classname), name="aggregate gate")
    if record["verdict"] == "leak":
        failures += 1
        ET.SubElement(
            case, "failure", type="leak", message=_xml_text("; ".join(record["triggered"]))
        )
    elif record["verdict"] == "unscored":
        # The job exits 2: a skip would show a green dashboard for a map nobody measured.
        errors += 1
        ET.SubElement(case, "error", type="unscored", message="no camera could be scored")
    tests = len(record["cameras"]) + 1
    suite.set("tests", str(tests))
    suite.set("failures", str(failures))
    suite.set("errors", str(errors))
    suite.set("skipped", str(skipped))
    suite.set("time", f"{total_time:.3f}")
    return tests, failures, skipped, errors


def junit_xml(records: list[dict], command: str) -> bytes:
    """JUnit XML: one suite per variant, one test case per camera plus the aggregate gate."""
    root = ET.Element("testsuites", name=_xml_text(f"sfmaudit: {command}"))
    totals = [0, 0, 0, 0]
    for rec in records:
        label = re.sub(r"[^A-Za-z0-9]+", "_", rec["label"]).strip("_") or "variant"
        counts = _suite(
            root, f"{rec['label']} ({rec['variant']}, {rec['attack']})", rec, f"sfmaudit.{label}"
        )
        totals = [a + b for a, b in zip(totals, counts, strict=True)]
    root.set("tests", str(totals[0]))
    root.set("failures", str(totals[1]))
    root.set("skipped", str(totals[2]))
    root.set("errors", str(totals[3]))
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


# ---------------------------------------------------------------- HTML
