import os

os.environ.setdefault("MPLBACKEND", "Agg")

import pytest  # noqa: E402

import optcal as oc  # noqa: E402

PAPER = ("paper_3dof", "paper_4dof", "paper_5dof")


@pytest.fixture(scope="session", params=PAPER)
def paper_problem(request):
    return oc.load_problem(request.param)


@pytest.fixture(scope="module")
def p4():
    return oc.load_problem("paper_4dof")
