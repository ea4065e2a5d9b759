/* Minimal use of the generated kinematics. Usage:
 *   ./example                 poses of the camera at all-zero joints, and a zero residual
 *   ./example - < configs.txt one line per configuration, CHAIN q1 ... qn; prints CHAIN and T (16 values) */
#include <stdio.h>
#include <string.h>
#include "poecal_robot.h"

static void print_pose(const char* chain, const double T[16]) {
    printf("%s", chain);
    for (int i = 0; i < 16; ++i) printf(" %.17g", T[i]);
    printf("\n");
}

int main(int argc, char** argv) {
    double T[16];
    if (argc > 1 && strcmp(argv[1], "-") != 0) { fprintf(stderr, "usage: example [- < configs.txt]\n"); return 2; }
    char chain[32];
    if (argc > 1) {
        while (scanf("%31s", chain) == 1) {
            if (strcmp(chain, "left") == 0) {
                double q[POECAL_LEFT_N_JOINTS];
                for (int i = 0; i < POECAL_LEFT_N_JOINTS; ++i) if (scanf("%lf", &q[i]) != 1) return 1;
                if (poecal_fk_left(q, T)) return 1;
                print_pose("left", T);
                continue;
            }
            if (strcmp(chain, "right") == 0) {
                double q[POECAL_RIGHT_N_JOINTS];
                for (int i = 0; i < POECAL_RIGHT_N_JOINTS; ++i) if (scanf("%lf", &q[i]) != 1) return 1;
                if (poecal_fk_right(q, T)) return 1;
                print_pose("right", T);
                continue;
            }
            fprintf(stderr, "unknown chain %s\n", chain);
            return 1;
        }
        return 0;
    }
    {
        double q[POECAL_LEFT_N_JOINTS] = {0};
        double r[6], J[6 * POECAL_N_PARAMS];
        double I[16] = {1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1};
        if (poecal_fk_left(q, T)) return 1;
        print_pose("left", T);
        if (poecal_residual_left(q, q, I, poecal_params_calibrated, r, J)) return 1;
        printf("left residual of a still pair: %g %g %g %g %g %g\n", r[0], r[1], r[2], r[3], r[4], r[5]);
    }
    {
        double q[POECAL_RIGHT_N_JOINTS] = {0};
        double r[6], J[6 * POECAL_N_PARAMS];
        double I[16] = {1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1};
        if (poecal_fk_right(q, T)) return 1;
        print_pose("right", T);
        if (poecal_residual_right(q, q, I, poecal_params_calibrated, r, J)) return 1;
        printf("right residual of a still pair: %g %g %g %g %g %g\n", r[0], r[1], r[2], r[3], r[4], r[5]);
    }
    return 0;
}
