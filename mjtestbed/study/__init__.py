"""Parameter studies built on runs: `mjtestbed study tracking` (tracking error against inflation).

    from mjtestbed.study import QUICK_SPEC, run_study
    result = run_study(QUICK_SPEC, "studies/quick")          # or backend="ray"
    result.results, result.recommendations                   # frozen dataclasses; the report is written too

Each case is one flight; the inflation axis is replayed over its saved trajectory (runtime/replay.py).
"""

from mjtestbed.study.analysis import (
                                      PAPER_INFLATION,
                                      CaseResult,
                                      Measurement,
                                      Recommendation,
                                      measure_run,
                                      recommend,
)
from mjtestbed.study.execute import (
                                      BACKENDS,
                                      StudyResult,
                                      cached_state,
                                      case_dir,
                                      is_finished,
                                      run_case,
                                      run_study,
)
from mjtestbed.study.spec import (
                                      DEFAULT_SPEC,
                                      QUICK_SPEC,
                                      Case,
                                      StudyError,
                                      StudySpec,
                                      Sweep,
                                      Wind,
                                      expand_cases,
                                      load_spec,
                                      override_spec,
                                      spec_from_table,
                                      spec_to_toml,
)

__all__ = [
    "BACKENDS", "DEFAULT_SPEC", "PAPER_INFLATION", "QUICK_SPEC", "Case", "CaseResult", "Measurement",
    "Recommendation", "StudyError", "StudyResult", "StudySpec", "Sweep", "Wind", "cached_state", "case_dir", "expand_cases",
    "is_finished", "load_spec", "measure_run", "override_spec", "recommend", "run_case", "run_study",
    "spec_from_table", "spec_to_toml",
]
