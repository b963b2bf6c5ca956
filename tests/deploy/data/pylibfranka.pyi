# pylibfranka 0.21.2 (libfranka 0.21.2): the part of its Python API for torque control, the robot's
# state and its errors, written by hand from the bindings (pylibfranka/src/pylibfranka.cpp of
# https://github.com/frankarobotics/libfranka at tag 0.21.2, commit 9f9304ec; unchanged at 6474466b,
# the next commit) and the C++ headers they bind (include/franka/robot.h, robot_state.h,
# control_types.h).
#
# Test data: tests/deploy/test_franka.py checks every pylibfranka call and attribute of
# erg_jax/deploy/franka.py against these signatures, without pylibfranka installed (and this
# file against pylibfranka where it is installed).
#
# Conventions, as pybind11 makes them: an argument bound without py::arg is positional only and
# named arg0, arg1, ... (the "/" below); a C++ std::array<double, N> is a Python list of N floats
# ("FixedSize(N)", pybind11-stubgen's notation), a std::array<bool, N> one of N bools; a
# def_readwrite member is an attribute that can be set, a def_property_readonly one a property.

from typing import Annotated

class FrankaException(Exception): ...
class CommandException(RuntimeError): ...
class NetworkException(RuntimeError): ...
class ControlException(RuntimeError): ...
class InvalidOperationException(RuntimeError): ...
class RealtimeException(RuntimeError): ...

class Duration:
    def to_sec(self) -> float: ...

class ControllerMode:
    JointImpedance: "ControllerMode"
    CartesianImpedance: "ControllerMode"

class RealtimeConfig:
    kEnforce: "RealtimeConfig"
    kIgnore: "RealtimeConfig"

class RobotMode:
    Other: "RobotMode"
    Idle: "RobotMode"
    Move: "RobotMode"
    Guiding: "RobotMode"
    Reflex: "RobotMode"
    UserStopped: "RobotMode"
    AutomaticErrorRecovery: "RobotMode"

class Errors:
    def __init__(self) -> None: ...
    def __bool__(self) -> bool: ...
    @property
    def joint_position_limits_violation(self) -> bool: ...
    @property
    def joint_velocity_violation(self) -> bool: ...
    @property
    def joint_reflex(self) -> bool: ...
    @property
    def cartesian_reflex(self) -> bool: ...
    @property
    def communication_constraints_violation(self) -> bool: ...
    @property
    def power_limit_violation(self) -> bool: ...
    @property
    def tau_j_range_violation(self) -> bool: ...
    @property
    def controller_torque_discontinuity(self) -> bool: ...
    @property
    def instability_detected(self) -> bool: ...

class RobotState:
    q: Annotated[list[float], "FixedSize(7)"]
    q_d: Annotated[list[float], "FixedSize(7)"]
    dq: Annotated[list[float], "FixedSize(7)"]
    dq_d: Annotated[list[float], "FixedSize(7)"]
    ddq_d: Annotated[list[float], "FixedSize(7)"]
    tau_J: Annotated[list[float], "FixedSize(7)"]
    tau_J_d: Annotated[list[float], "FixedSize(7)"]
    dtau_J: Annotated[list[float], "FixedSize(7)"]
    tau_ext_hat_filtered: Annotated[list[float], "FixedSize(7)"]
    theta: Annotated[list[float], "FixedSize(7)"]
    dtheta: Annotated[list[float], "FixedSize(7)"]
    O_T_EE: Annotated[list[float], "FixedSize(16)"]
    O_T_EE_d: Annotated[list[float], "FixedSize(16)"]
    O_T_EE_c: Annotated[list[float], "FixedSize(16)"]
    F_T_EE: Annotated[list[float], "FixedSize(16)"]
    F_T_NE: Annotated[list[float], "FixedSize(16)"]
    NE_T_EE: Annotated[list[float], "FixedSize(16)"]
    EE_T_K: Annotated[list[float], "FixedSize(16)"]
    m_ee: float
    I_ee: Annotated[list[float], "FixedSize(9)"]
    F_x_Cee: Annotated[list[float], "FixedSize(3)"]
    m_load: float
    I_load: Annotated[list[float], "FixedSize(9)"]
    F_x_Cload: Annotated[list[float], "FixedSize(3)"]
    m_total: float
    I_total: Annotated[list[float], "FixedSize(9)"]
    F_x_Ctotal: Annotated[list[float], "FixedSize(3)"]
    elbow: Annotated[list[float], "FixedSize(2)"]
    elbow_d: Annotated[list[float], "FixedSize(2)"]
    elbow_c: Annotated[list[float], "FixedSize(2)"]
    delbow_c: Annotated[list[float], "FixedSize(2)"]
    ddelbow_c: Annotated[list[float], "FixedSize(2)"]
    joint_contact: Annotated[list[float], "FixedSize(7)"]
    cartesian_contact: Annotated[list[float], "FixedSize(6)"]
    joint_collision: Annotated[list[float], "FixedSize(7)"]
    cartesian_collision: Annotated[list[float], "FixedSize(6)"]
    O_F_ext_hat_K: Annotated[list[float], "FixedSize(6)"]
    K_F_ext_hat_K: Annotated[list[float], "FixedSize(6)"]
    O_dP_EE_d: Annotated[list[float], "FixedSize(6)"]
    O_dP_EE_c: Annotated[list[float], "FixedSize(6)"]
    O_ddP_EE_c: Annotated[list[float], "FixedSize(6)"]
    O_ddP_O: Annotated[list[float], "FixedSize(3)"]
    current_errors: Errors
    last_motion_errors: Errors
    control_command_success_rate: float
    robot_mode: RobotMode
    time: Duration

class Torques:
    tau_J: Annotated[list[float], "FixedSize(7)"]
    motion_finished: bool
    def __init__(self, arg0: Annotated[list[float], "FixedSize(7)"], /) -> None: ...

class JointPositions:
    q: Annotated[list[float], "FixedSize(7)"]
    motion_finished: bool
    def __init__(self, arg0: Annotated[list[float], "FixedSize(7)"], /) -> None: ...

class JointVelocities:
    dq: Annotated[list[float], "FixedSize(7)"]
    motion_finished: bool
    def __init__(self, arg0: Annotated[list[float], "FixedSize(7)"], /) -> None: ...

class ActiveControlBase:
    def readOnce(self) -> tuple[RobotState, Duration]: ...
    # bound for Torques, JointPositions, JointVelocities, CartesianPose and CartesianVelocities
    def writeOnce(self, arg0: Torques, /) -> None: ...

class Robot:
    def __init__(self, robot_ip_address: str, realtime_config: RealtimeConfig = ...) -> None: ...
    def start_torque_control(self) -> ActiveControlBase: ...
    def start_joint_position_control(self, arg0: ControllerMode, /) -> ActiveControlBase: ...
    def start_joint_velocity_control(self, arg0: ControllerMode, /) -> ActiveControlBase: ...
    def start_cartesian_pose_control(self, arg0: ControllerMode, /) -> ActiveControlBase: ...
    def start_cartesian_velocity_control(self, arg0: ControllerMode, /) -> ActiveControlBase: ...
    def set_collision_behavior(self, lower_torque_thresholds: Annotated[list[float], "FixedSize(7)"],
                               upper_torque_thresholds: Annotated[list[float], "FixedSize(7)"],
                               lower_force_thresholds: Annotated[list[float], "FixedSize(6)"],
                               upper_force_thresholds: Annotated[list[float], "FixedSize(6)"]) -> None: ...
    def set_joint_impedance(self, arg0: Annotated[list[float], "FixedSize(7)"], /) -> None: ...
    def set_cartesian_impedance(self, arg0: Annotated[list[float], "FixedSize(6)"], /) -> None: ...
    def set_K(self, arg0: Annotated[list[float], "FixedSize(16)"], /) -> None: ...
    def set_EE(self, arg0: Annotated[list[float], "FixedSize(16)"], /) -> None: ...
    # load_mass kg, F_x_Cload (3,) m in the flange frame, load_inertia (9,) kg·m² column-major
    def set_load(self, arg0: float, arg1: Annotated[list[float], "FixedSize(3)"],
                 arg2: Annotated[list[float], "FixedSize(9)"], /) -> None: ...
    def automatic_error_recovery(self) -> None: ...
    def read_once(self) -> RobotState: ...
    def stop(self) -> None: ...
