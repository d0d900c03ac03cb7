"""Configuration: TOML into validated dataclasses; every error names the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from copilot.config import CopilotConfig, load_config
from copilot.errors import ConfigError, CopilotError


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "setup.toml"
    p.write_text(text)
    return p


def test_defaults_describe_the_simulated_setup() -> None:
    cfg = load_config(None)
    assert cfg == CopilotConfig()
    assert cfg.leader.driver == "sim" and cfg.follower.driver == "mujoco"
    assert cfg.map.alpha == 2.0 and cfg.map.presets == (2.0, 0.5)
    assert cfg.safety.watchdog_ms == 50.0 and cfg.safety.blend_s == 0.3
    assert cfg.loops.control_hz == 1000.0


def test_full_file_round_trip(tmp_path: Path) -> None:
    cfg = load_config(
        write(
            tmp_path,
            """
[leader]
driver = "sim"
home = [0.0, 0.2, -0.4]
[follower]
urdf = "ur_description/urdf/ur5_robot.urdf"
ee_frame = "tool0"
home = [0, -1.2, 1.5, -1.9, -1.57, 0]
[map]
alpha = 1
presets = [2.0, 0.5, 1.0]
c_t = [0.4, 0.1, 0.3]
alignment = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
box_lo = [-1, -1, 0]
box_hi = [1, 1, 1]
[loops]
control_hz = 500
[safety]
watchdog_ms = 30
[gains]
policy_kp = 12.0
[policy]
kind = "replay"
""",
        )
    )
    assert cfg.map.alpha == 1.0 and isinstance(cfg.map.alpha, float)
    assert cfg.map.alignment[0] == (0, -1, 0)
    assert cfg.follower.home[1] == -1.2
    assert cfg.loops.control_hz == 500.0
    assert cfg.gains.policy_kp == 12.0


@pytest.mark.parametrize(
    "text, match",
    [
        ("[map]\nalpha = -1\n", r"setup\.toml: \[map\] alpha: must be a finite number > 0, got -1"),
        ("[map]\nalpha = 0\n", r"\[map\] alpha"),
        ("[map]\nalpha = nan\n", r"\[map\] alpha"),
        ("[map]\nalpah = 2.0\n", r"\[map\] alpah: unknown key; valid keys: alpha"),
        ("[mapp]\nalpha = 2.0\n", r"\[mapp\]: unknown section; valid sections: leader"),
        ("[map]\nbox_lo = [0, 0, 0]\nbox_hi = [1, 0, 1]\n", r"\[map\] box_lo/box_hi: the box has no volume on axis y"),
        ("[map]\nalignment = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]\n", r"\[map\] alignment: must be a 3x3 rotation"),
        ("[map]\nalignment = [[2, 0, 0], [0, 2, 0], [0, 0, 2]]\n", r"\[map\] alignment"),
        ("[map]\nc_t = [0.4, 0.0]\n", r"\[map\] c_t: must be 3 finite numbers"),
        ("[map]\npresets = [2.0, -0.5]\n", r"\[map\] presets"),
        ("[map]\nalpha_step = 1.0\n", r"\[map\] alpha_step"),
        ("[safety]\nwatchdog_ms = 0\n", r"\[safety\] watchdog_ms"),
        ("[safety]\nvelocity_scale = 1.5\n", r"\[safety\] velocity_scale"),
        ("[loops]\npolicy_hz = 2000\n", r"\[loops\] policy_hz: must not exceed control_hz"),
        ("[gains]\npolicy_kp = 0.0\n", r"\[gains\] policy_kp: must be stiffer than teleop_kp"),
        ("[gains]\nforce_max_n = -5\n", r"\[gains\] force_max_n"),
        ('[policy]\nkind = "diffusion"\n', r"\[policy\] kind: must be one of replay, act"),
        ('[policy]\nkind = "act"\n', r"\[policy\] checkpoint: required"),
        ("[follower]\nurdf = 3\n", r"\[follower\] urdf: must be a string"),
        ("[follower]\nhome = 0.5\n", r"\[follower\] home: must be a list"),
        ("map = 3\n", r"setup\.toml: map: must be a table"),
        ("[map\nalpha = 1\n", r"setup\.toml: not valid TOML"),
    ],
)
def test_every_config_error_names_file_and_key(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        load_config(write(tmp_path, text))
    assert isinstance(info.value, CopilotError) and isinstance(info.value, ValueError)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.toml: no such config file"):
        load_config(tmp_path / "nope.toml")


def test_unknown_driver_lists_known(tmp_path: Path) -> None:
    from copilot.kinematics import RobotModel, reference_leader_urdf
    from copilot.registry import make_leader

    cfg = load_config(write(tmp_path, '[leader]\ndriver = "telepathy"\n'))
    with pytest.raises(ConfigError, match=r"unknown leader driver .telepathy.; known: .*sim"):
        make_leader(cfg, RobotModel(reference_leader_urdf(), "handle"))


def test_a_follower_drivers_table_is_its_own_typed_section_checked_at_load(tmp_path: Path) -> None:
    from drivers.can_motors.arm import CanArmConfig
    from drivers.franka.config import FrankaConfig

    cfg = load_config(
        write(
            tmp_path,
            '[follower]\ndriver = "can"\n[follower.can]\ninterface = "virtual"\nchannel = "x"\n'
            '[follower.can.joints]\npanda_joint1 = { id = 1, motor = "DM4310" }\n',
        )
    )
    assert isinstance(cfg.follower.can, CanArmConfig) and cfg.follower.can.interface == "virtual"
    assert cfg.follower.franka is None  # another driver's section is not made up
    franka = load_config(write(tmp_path, '[follower]\ndriver = "franka"\n[follower.franka]\nip = "10.0.0.2"\n')).follower
    assert isinstance(franka.franka, FrankaConfig) and franka.franka.ip == "10.0.0.2" and franka.can is None
    # A bad key of the driver's own table fails when the file is loaded, not when the arm connects.
    with pytest.raises(ConfigError, match=r"\[follower\.can\] bitrat"):
        load_config(write(tmp_path, '[follower]\ndriver = "can"\n[follower.can]\nbitrat = 1000000\n'))
    with pytest.raises(ConfigError, match=r"can: driver 'can' needs a \[follower.can\] table"):
        load_config(write(tmp_path, '[follower]\ndriver = "can"\n'))


def test_the_core_configuration_imports_no_driver_unless_one_is_chosen() -> None:
    import subprocess
    import sys

    code = (
        "import sys; from copilot.config import load_config, CopilotConfig; load_config(None); CopilotConfig(); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('drivers', 'sim', 'policy', 'tui')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_a_leader_key_from_before_the_device_sections_says_where_it_went(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"\[leader\] port: moved to \[leader.serial\] port"):
        load_config(write(tmp_path, '[leader]\ndriver = "serial"\nport = "leader-port"\n'))
    with pytest.raises(ConfigError, match=r"\[leader\] can_motor_ids: moved to \[leader.can\] motor_ids"):
        load_config(write(tmp_path, "[leader]\ncan_motor_ids = [1, 2, 3]\n"))
    with pytest.raises(ConfigError, match=r"\[leader\] imu_rest_s: moved to \[leader.serial.imu\] rest_s"):
        load_config(write(tmp_path, "[leader]\nimu_rest_s = 1.0\n"))
    with pytest.raises(ConfigError, match=r"\[leader\] prot: unknown key; valid keys: driver, urdf, ee_frame, home, serial, can"):
        load_config(write(tmp_path, '[leader]\nprot = "x"\n'))
