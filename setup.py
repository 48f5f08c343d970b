"""ament_python package knee_contact (also a plain pip-installable package)."""

from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "knee_contact"
HERE = Path(__file__).parent


def _requirements() -> list[str]:
    lines = (HERE / "requirements.txt").read_text().splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")]


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "bench"]),
    python_requires=">=3.10",
    install_requires=_requirements(),
    extras_require={"test": ["pytest>=7", "hypothesis>=6", "ruff>=0.5"]},
    # pip ignores setup.cfg's install_scripts, so what `ros2 run` looks for (the ament
    # index marker, package.xml, config) is installed as data files.
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", [str(p) for p in sorted(Path("config").glob("*.yaml"))]),
    ],
    zip_safe=False,
    maintainer="knee_contact developers",
    maintainer_email="dev@knee-contact.invalid",
    description="Elastic-foundation and surrogate contact models of a knee replacement, with ROS 2 nodes",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "knee-contact = knee_contact.cli:main",
        ],
    },
)
