#include "poecal_robot.h"
#include "poecal_model.h"

const char* const poecal_param_names[POECAL_N_PARAMS] = {
    "L_Sole_joint.wx",
    "L_Sole_joint.wy",
    "L_Sole_joint.wz",
    "L_Sole_joint.vx",
    "L_Sole_joint.vy",
    "L_Sole_joint.vz",
    "L_AnkleRoll.wx",
    "L_AnkleRoll.wy",
    "L_AnkleRoll.wz",
    "L_AnkleRoll.vx",
    "L_AnkleRoll.vy",
    "L_AnkleRoll.vz",
    "L_AnklePitch.wx",
    "L_AnklePitch.wy",
    "L_AnklePitch.wz",
    "L_AnklePitch.vx",
    "L_AnklePitch.vy",
    "L_AnklePitch.vz",
    "L_KneePitch.wx",
    "L_KneePitch.wy",
    "L_KneePitch.wz",
    "L_KneePitch.vx",
    "L_KneePitch.vy",
    "L_KneePitch.vz",
    "L_HipPitch.wx",
    "L_HipPitch.wy",
    "L_HipPitch.wz",
    "L_HipPitch.vx",
    "L_HipPitch.vy",
    "L_HipPitch.vz",
    "L_HipRoll.wx",
    "L_HipRoll.wy",
    "L_HipRoll.wz",
    "L_HipRoll.vx",
    "L_HipRoll.vy",
    "L_HipRoll.vz",
    "L_HipYaw.wx",
    "L_HipYaw.wy",
    "L_HipYaw.wz",
    "L_HipYaw.vx",
    "L_HipYaw.vy",
    "L_HipYaw.vz",
    "camera_mount.wx",
    "camera_mount.wy",
    "camera_mount.wz",
    "camera_mount.vx",
    "camera_mount.vy",
    "camera_mount.vz",
    "R_Sole_joint.wx",
    "R_Sole_joint.wy",
    "R_Sole_joint.wz",
    "R_Sole_joint.vx",
    "R_Sole_joint.vy",
    "R_Sole_joint.vz",
    "R_AnkleRoll.wx",
    "R_AnkleRoll.wy",
    "R_AnkleRoll.wz",
    "R_AnkleRoll.vx",
    "R_AnkleRoll.vy",
    "R_AnkleRoll.vz",
    "R_AnklePitch.wx",
    "R_AnklePitch.wy",
    "R_AnklePitch.wz",
    "R_AnklePitch.vx",
    "R_AnklePitch.vy",
    "R_AnklePitch.vz",
    "R_KneePitch.wx",
    "R_KneePitch.wy",
    "R_KneePitch.wz",
    "R_KneePitch.vx",
    "R_KneePitch.vy",
    "R_KneePitch.vz",
    "R_HipPitch.wx",
    "R_HipPitch.wy",
    "R_HipPitch.wz",
    "R_HipPitch.vx",
    "R_HipPitch.vy",
    "R_HipPitch.vz",
    "R_HipRoll.wx",
    "R_HipRoll.wy",
    "R_HipRoll.wz",
    "R_HipRoll.vx",
    "R_HipRoll.vy",
    "R_HipRoll.vz",
    "R_HipYaw.wx",
    "R_HipYaw.wy",
    "R_HipYaw.wz",
    "R_HipYaw.vx",
    "R_HipYaw.vy",
    "R_HipYaw.vz"
};

const double poecal_params_calibrated[POECAL_N_PARAMS] = {
    0.0, 0.0, 0.0, 0.0, 0.0, -0.075,
    0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
    0.0, 0.0, 0.0, 0.06, 0.0, -0.368,
    0.0, 0.0, 0.0, 0.152, 0.0, -0.339,
    0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
    0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
    0.0, 0.0, 0.0, 0.0, 0.105, -0.1119,
    0.0, 0.0, 0.5240000000000002, 0.048510000000000005, -0.013413607038436708, 0.5861,
    0.0, 0.0, 0.0, 0.0, 0.0, -0.075,
    0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
    0.0, 0.0, 0.0, 0.06, 0.0, -0.368,
    0.0, 0.0, 0.0, 0.152, 0.0, -0.339,
    0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
    0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
    0.0, 0.0, 0.0, 0.0, -0.105, -0.1119
};

const char* const poecal_left_joint_names[POECAL_LEFT_N_JOINTS] = {"L_AnkleRoll", "L_AnklePitch", "L_KneePitch", "L_HipPitch", "L_HipRoll", "L_HipYaw"};

int poecal_fk_left(const double q[POECAL_LEFT_N_JOINTS], double T[16]) {
    const double* arg[1] = {q};
    double* res[1] = {T};
    long long int iw[1];
    double w[45];
    return poecal_fk_left_kernel(arg, res, iw, w, 0);
}

int poecal_residual_left(const double q_a[POECAL_LEFT_N_JOINTS], const double q_b[POECAL_LEFT_N_JOINTS],
    const double dg[16], const double p[POECAL_N_PARAMS], double r[6], double J[6 * POECAL_N_PARAMS]) {
    const double* arg[4] = {q_a, q_b, dg, p};
    double* res[2] = {r, J};
    long long int iw[1];
    double w[2189];
    return poecal_residual_left_kernel(arg, res, iw, w, 0);
}

int poecal_anchored_residual_left(const double q[POECAL_LEFT_N_JOINTS], const double T[16],
    const double A[16], const double p[POECAL_N_PARAMS], double r[6], double J_A[36],
    double J[6 * POECAL_N_PARAMS]) {
    const double* arg[4] = {q, T, A, p};
    double* res[3] = {r, J_A, J};
    long long int iw[1];
    double w[1189];
    return poecal_anchored_residual_left_kernel(arg, res, iw, w, 0);
}

const char* const poecal_right_joint_names[POECAL_RIGHT_N_JOINTS] = {"R_AnkleRoll", "R_AnklePitch", "R_KneePitch", "R_HipPitch", "R_HipRoll", "R_HipYaw"};

int poecal_fk_right(const double q[POECAL_RIGHT_N_JOINTS], double T[16]) {
    const double* arg[1] = {q};
    double* res[1] = {T};
    long long int iw[1];
    double w[45];
    return poecal_fk_right_kernel(arg, res, iw, w, 0);
}

int poecal_residual_right(const double q_a[POECAL_RIGHT_N_JOINTS], const double q_b[POECAL_RIGHT_N_JOINTS],
    const double dg[16], const double p[POECAL_N_PARAMS], double r[6], double J[6 * POECAL_N_PARAMS]) {
    const double* arg[4] = {q_a, q_b, dg, p};
    double* res[2] = {r, J};
    long long int iw[1];
    double w[2195];
    return poecal_residual_right_kernel(arg, res, iw, w, 0);
}

int poecal_anchored_residual_right(const double q[POECAL_RIGHT_N_JOINTS], const double T[16],
    const double A[16], const double p[POECAL_N_PARAMS], double r[6], double J_A[36],
    double J[6 * POECAL_N_PARAMS]) {
    const double* arg[4] = {q, T, A, p};
    double* res[3] = {r, J_A, J};
    long long int iw[1];
    double w[1192];
    return poecal_anchored_residual_right_kernel(arg, res, iw, w, 0);
}
