import os

os.environ.setdefault("MPLBACKEND", "Agg")

import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

# Property tests draw the same examples on every run (same seed, same result), without deadlines
# (a first call may compile a model).
settings.register_profile("optcal", derandomize=True, deadline=None)
settings.load_profile("optcal")

import optcal as oc  # noqa: E402

PAPER = ("paper_3dof", "paper_4dof", "paper_5dof")


@pytest.fixture(scope="session", params=PAPER)
def paper_problem(request):
    return oc.load_problem(request.param)


@pytest.fixture(scope="module")
def p4():
    return oc.load_problem("paper_4dof")


@pytest.fixture(scope="module")
def p3():
    return oc.load_problem("paper_3dof")


@pytest.fixture(scope="module")
def pool3(p3):
    return oc.Pool(p3)  # the 30° grid: 1728 candidates, m = 12
