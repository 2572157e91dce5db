"""Running every TcUnit test of a project and judging each one, as ``cdpr-plc-mock test`` does.

A test passes only if its suite ran it, it called ``TEST_FINISHED()``, it made
at least one assertion and none failed. A suite whose tests never ran (not
instantiated in the test program, or the program stopped early) fails them.
"""

from __future__ import annotations

from dataclasses import dataclass

from .project import Project

__all__ = ["Outcome", "run_all_tests"]


@dataclass(frozen=True)
class Outcome:
    suite: str
    name: str
    failures: tuple[str, ...]      # empty: passed

    @property
    def passed(self) -> bool:
        return not self.failures


def run_all_tests(project: Project, program: str = "PRG_TEST",
                  max_cycles: int = 10_000) -> list[Outcome]:
    """Cycle ``program`` until every test finished (or ``max_cycles``) and judge every
    ``TEST('...')`` of the sources (TEST needs a constant name), in source order."""
    if program.lower() not in project.c.programs:
        raise KeyError(f"no PROGRAM {program} in {project.plcproj_path}")
    plc = project.instantiate(programs=[program])
    results = {(r.suite, r.name): r for r in plc.run_tcunit(max_cycles=max_cycles)}
    outcomes: list[Outcome] = []
    for suite, name in project.tcunit_tests():
        result = results.pop((suite, name), None)
        if result is None:
            reasons: tuple[str, ...] = (f"never ran its TEST() in {max_cycles} cycles of "
                                        f"{program}",)
        elif not result.finished:
            reasons = tuple(result.failures) + (
                f"did not call TEST_FINISHED() in {max_cycles} cycles",)
        elif result.assertions == 0:
            reasons = ("asserted nothing",)
        else:
            reasons = tuple(result.failures)
        outcomes.append(Outcome(suite, name, reasons))
    return outcomes
