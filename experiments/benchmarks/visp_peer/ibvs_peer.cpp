// ViSP peer of vsplan's loop benchmark (experiments/benchmarks/servo_speed.py --peer visp).
//
// One IBVS iteration as ViSP's tutorials write it (tutorial-ibvs-4pts): the simulated camera's pose,
// the four points projected (vpPoint::track), the features built (vpFeatureBuilder), the interaction
// matrix and the control law (vpServo::computeControlLaw), the velocity applied (vpSimulatorCamera).
//
// Usage: ibvs_peer MODE ITERATIONS BATCHES GAIN DT gMo[16] gMi[16] oP[12]
//   MODE: current | desired | mean (vpServo's interaction matrix type)
//   gMo: the target in the goal camera frame, gMi: the initial camera in the goal camera frame (row-major 4x4),
//   oP: the four points in the target frame (m).
// Each batch starts at the initial pose and runs ITERATIONS iterations (fewer if a point goes behind the
// camera, which vpFeatureBuilder refuses); the batch's mean time per iteration is one sample. Prints one JSON object: the medians over the batches (us) of the whole iteration and of
// computeControlLaw alone, and the final feature error of the last batch.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

#include <visp3/core/vpHomogeneousMatrix.h>
#include <visp3/core/vpPoint.h>
#include <visp3/robot/vpSimulatorCamera.h>
#include <visp3/visual_features/vpFeatureBuilder.h>
#include <visp3/visual_features/vpFeaturePoint.h>
#include <visp3/vs/vpServo.h>

namespace {

vpHomogeneousMatrix read_pose(char **argv) {
  vpHomogeneousMatrix M;
  for (unsigned r = 0; r < 4; ++r)
    for (unsigned c = 0; c < 4; ++c) M[r][c] = std::atof(argv[4 * r + c]);
  return M;
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

}  // namespace

int main(int argc, char **argv) {
  const int n_fixed = 6, n_pose = 16, n_points = 4;
  if (argc != n_fixed + 2 * n_pose + 3 * n_points) {
    std::fprintf(stderr, "usage: ibvs_peer MODE ITERATIONS BATCHES GAIN DT gMo[16] gMi[16] oP[12]\n");
    return 2;
  }
  const std::string mode = argv[1];
  const int iterations = std::atoi(argv[2]);
  const int batches = std::atoi(argv[3]);
  const double gain = std::atof(argv[4]);
  const double dt = std::atof(argv[5]);
  vpServo::vpServoIteractionMatrixType type;
  if (mode == "current") type = vpServo::CURRENT;
  else if (mode == "desired") type = vpServo::DESIRED;
  else if (mode == "mean") type = vpServo::MEAN;
  else {
    std::fprintf(stderr, "ibvs_peer: MODE must be current, desired or mean, not %s\n", mode.c_str());
    return 2;
  }
  const vpHomogeneousMatrix cdMo = read_pose(argv + n_fixed);
  const vpHomogeneousMatrix gMi = read_pose(argv + n_fixed + n_pose);
  const vpHomogeneousMatrix ciMo = gMi.inverse() * cdMo;
  std::vector<vpPoint> point(n_points);
  for (int i = 0; i < n_points; ++i) {
    char **p = argv + n_fixed + 2 * n_pose + 3 * i;
    point[i].setWorldCoordinates(std::atof(p[0]), std::atof(p[1]), std::atof(p[2]));
  }

  std::vector<double> iteration_us, law_us;
  int min_done = iterations;
  double final_error = 0.0;
  for (int b = 0; b < batches; ++b) {
    vpServo task;
    task.setServo(vpServo::EYEINHAND_CAMERA);
    task.setInteractionMatrixType(type);
    task.setLambda(gain);
    std::vector<vpFeaturePoint> s(n_points), sd(n_points);
    for (int i = 0; i < n_points; ++i) {
      point[i].track(cdMo);
      vpFeatureBuilder::create(sd[i], point[i]);
      point[i].track(ciMo);
      vpFeatureBuilder::create(s[i], point[i]);
      task.addFeature(s[i], sd[i]);
    }
    vpSimulatorCamera robot;
    robot.setSamplingTime(dt);
    robot.setMaxTranslationVelocity(1e3);
    robot.setMaxRotationVelocity(1e3);
    vpHomogeneousMatrix wMc, cMo;
    robot.getPosition(wMc);
    const vpHomogeneousMatrix wMo = wMc * ciMo;

    double law = 0.0;
    int done = 0;
    auto t_end = std::chrono::steady_clock::now();
    const auto t0 = t_end;
    try {
      for (; done < iterations; ++done) {
        robot.getPosition(wMc);
        cMo = wMc.inverse() * wMo;
        for (int i = 0; i < n_points; ++i) {
          point[i].track(cMo);
          vpFeatureBuilder::create(s[i], point[i]);
        }
        const auto l0 = std::chrono::steady_clock::now();
        const vpColVector v = task.computeControlLaw();
        law += std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now() - l0).count();
        robot.setVelocity(vpRobot::CAMERA_FRAME, v);
        t_end = std::chrono::steady_clock::now();
      }
    } catch (const vpException &) {
      // a point went behind the camera (vpFeatureBuilder refuses it): the batch ends with the iterations done
    }
    min_done = std::min(min_done, done);
    if (done == 0) continue;
    const double total = std::chrono::duration<double, std::micro>(t_end - t0).count();
    iteration_us.push_back(total / done);
    law_us.push_back(law / done);
    final_error = task.getError().frobeniusNorm();
    task.kill();
  }
  if (iteration_us.empty()) {
    std::fprintf(stderr, "ibvs_peer: no iteration ran (a point is behind the initial camera)\n");
    return 1;
  }
  std::printf("{\"mode\": \"%s\", \"iteration_us\": %.4f, \"control_law_us\": %.4f, \"iterations\": %d, "
              "\"min_iterations_run\": %d, \"batches\": %d, \"final_error_normalized\": %.6g}\n",
              mode.c_str(), median(iteration_us), median(law_us), iterations, min_done, batches, final_error);
  return 0;
}
