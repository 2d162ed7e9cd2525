"""The whole SLAM config file (``configs/slam.yaml``): one section per stage, names checked.

Sections: ``frontend`` (:class:`~mmwave_slam.frontend.config.FrontendConfig`), ``backend``
(:class:`~mmwave_slam.backend.config.BackendConfig`), ``mapping``
(:class:`~mmwave_slam.mapping.config.MappingConfig`) and ``pipeline``
(:class:`~mmwave_slam.backend.pipeline.PipelineConfig`). A missing section takes its defaults; any
other top-level key is a ConfigError naming the file, the key and the allowed sections.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import yaml

from mmwave_slam.backend.config import BackendConfig
from mmwave_slam.backend.pipeline import PipelineConfig
from mmwave_slam.configs import CONFIG_DIR, SLAM_CONFIG, ConfigError, load_section, read_yaml
from mmwave_slam.frontend.config import FrontendConfig
from mmwave_slam.mapping.config import MappingConfig

DEFAULT_SLAM_CONFIG = SLAM_CONFIG
SECTIONS: dict[str, type] = {"frontend": FrontendConfig, "backend": BackendConfig, "mapping": MappingConfig,
                             "pipeline": PipelineConfig}


@dataclass
class SlamConfig:
    """Every stage's validated section, and the file it came from (None: all defaults)."""

    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    path: Path | None = None
    overrides: tuple[tuple[str, str], ...] = ()   # dotted keys set on top of the file

    def dump(self) -> dict[str, Any]:
        """The config as plain data (JSON-able), one key per section."""
        return {name: getattr(self, name).model_dump(mode="json") for name in SECTIONS}


def profile_path(robot) -> Path:
    """The SLAM profile a robot names (``Robot.slam_config``: a file in configs/ or a path), e.g.
    configs/slam_lidar.yaml for the CARMEN laser robot; configs/slam.yaml for the radar robots."""
    name = Path(getattr(robot, "slam_config", None) or DEFAULT_SLAM_CONFIG.name)
    path = name if name.is_absolute() or name.is_file() else CONFIG_DIR / name
    if not path.is_file():
        raise ConfigError(f"robot '{getattr(robot, 'name', robot)}': slam_config {name} not found (looked in {CONFIG_DIR})")
    return path


def config_data_with(overrides: Iterable[tuple[str, str]], path: str | Path | None = None) -> dict:
    """A SLAM config file (default slam.yaml) as a dict with dotted ``overrides`` set (values parsed as
    YAML), e.g. ``("frontend.icp.kernel", "0.3")``. Raises ConfigError for a key whose parent is not a
    section."""
    data = read_yaml(Path(path) if path is not None else DEFAULT_SLAM_CONFIG)
    for key, raw in overrides:
        node = data
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {key}: '{part}' is not a section of the SLAM config")
        node[leaf] = yaml.safe_load(raw)
    return data


def load_slam_config(path: str | Path | None = None, overrides: Iterable[tuple[str, str]] = ()) -> SlamConfig:
    """Read and validate a SLAM config (default ``configs/slam.yaml``) with optional dotted
    ``overrides``; raises ConfigError on an unknown section, a section that is not a mapping, or any
    invalid value (file and key named)."""
    path = Path(path) if path is not None else DEFAULT_SLAM_CONFIG
    overrides = tuple(overrides)
    data = config_data_with(overrides, path) if overrides else read_yaml(path)
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{path}: unknown top-level section(s) {unknown} (allowed: {', '.join(SECTIONS)})")
    parts = {name: load_section(model, name, path, data) for name, model in SECTIONS.items()}
    return SlamConfig(**parts, path=path, overrides=overrides)
