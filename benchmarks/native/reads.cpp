// The observation's SUMO reads made from C++, for benchmarks/bench_native_reads.py.
//
// Calls the libsumo C++ API that the Python module libsumo wraps, in the same process and
// on the same simulation (the module's library exports the C++ functions; the benchmark
// makes them global before it loads this file). It reads what
// charsim.sim.observation.ObservationBuilder.build reads of each vehicle: speed,
// acceleration, lane, lane position, leader and follower (with their speeds), pose,
// route index and the side neighbours of the lanes beside it. Not part of charsim: a
// measurement of what the reads themselves cost, without Python around them.
#include <libsumo/Edge.h>
#include <libsumo/Vehicle.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <string>
#include <vector>

using libsumo::Vehicle;

namespace {
constexpr int ND = 19;  // values per vehicle in out
std::vector<std::string> split(const char* ids, int n) {
    std::vector<std::string> v;
    v.reserve(n);
    for (int i = 0; i < n; ++i) {
        v.emplace_back(ids);
        ids += v.back().size() + 1;
    }
    return v;
}
}  // namespace

// ids: n NUL-terminated vehicle ids back to back; last: per vehicle the lane index and lane
// count of the last normal lane (the sides to ask for on a junction's internal lane);
// out: ND values per vehicle. Returns the number of vehicles whose reads failed.
extern "C" int cs_read(const char* ids, int n, const int* last, double gap_range, double* out) {
    static const int modes[4] = {2, 0, 3, 1};  // left leader, left follower, right ...
    int failed = 0;
    for (const std::string& vid : split(ids, n)) {
        double* o = out;
        out += ND;
        try {
            o[0] = Vehicle::getSpeed(vid);
            o[1] = Vehicle::getAcceleration(vid);
            const std::string lane = Vehicle::getLaneID(vid);
            o[2] = Vehicle::getLanePosition(vid);
            const auto xy = Vehicle::getPosition(vid);
            o[3] = xy.x;
            o[4] = xy.y;
            o[5] = Vehicle::getAngle(vid);
            o[6] = Vehicle::getRouteIndex(vid);
            for (int k = 7; k < ND; ++k) o[k] = NAN;
            const auto lead = Vehicle::getLeader(vid, gap_range);
            if (!lead.first.empty()) {
                o[7] = lead.second;
                o[8] = Vehicle::getSpeed(lead.first);
            }
            const auto fol = Vehicle::getFollower(vid, gap_range);
            if (!fol.first.empty()) {
                o[9] = fol.second;
                o[10] = Vehicle::getSpeed(fol.first);
            }
            int idx = last[0], lanes = last[1];
            if (!lane.empty() && lane[0] != ':') {
                idx = Vehicle::getLaneIndex(vid);
                lanes = libsumo::Edge::getLaneNumber(Vehicle::getRoadID(vid));
            }
            for (int k = 0; k < 4; ++k) {
                if (k < 2 ? idx >= lanes - 1 : idx <= 0) continue;  // no lane on that side
                const auto nb = Vehicle::getNeighbors(vid, modes[k]);
                if (nb.empty()) continue;
                size_t best = 0;
                for (size_t j = 1; j < nb.size(); ++j)
                    if (nb[j].second < nb[best].second) best = j;
                o[11 + 2 * k] = nb[best].second;
                o[12 + 2 * k] = Vehicle::getSpeed(nb[best].first);
            }
        } catch (...) {
            ++failed;
        }
        last += 2;
    }
    return failed;
}

// Seconds per call of each read, over every vehicle in ids, reps times (warm: SUMO's
// per-step caches are filled by the first call). res: speed, lane id, lane position,
// leader, follower, pose, one side's neighbours (left followers).
extern "C" void cs_calls(const char* ids, int n, int reps, double gap_range, double* res) {
    const std::vector<std::string> v = split(ids, n);
    volatile double sink = 0;
    auto each = [&](auto f) {
        const auto t = std::chrono::steady_clock::now();
        for (int r = 0; r < reps; ++r)
            for (const auto& s : v) f(s);
        return std::chrono::duration<double>(std::chrono::steady_clock::now() - t).count() / (reps * n);
    };
    res[0] = each([&](const std::string& s) { sink = sink + Vehicle::getSpeed(s); });
    res[1] = each([&](const std::string& s) { sink = sink + Vehicle::getLaneID(s).size(); });
    res[2] = each([&](const std::string& s) { sink = sink + Vehicle::getLanePosition(s); });
    res[3] = each([&](const std::string& s) { sink = sink + Vehicle::getLeader(s, gap_range).second; });
    res[4] = each([&](const std::string& s) { sink = sink + Vehicle::getFollower(s, gap_range).second; });
    res[5] = each([&](const std::string& s) { sink = sink + Vehicle::getPosition(s).x; });
    res[6] = each([&](const std::string& s) { sink = sink + Vehicle::getNeighbors(s, 0).size(); });
}

// The world's speed commands of one step (charsim.sim.world.World._drive, guard "full"):
// each vehicle's speed plus its commanded acceleration over dt, within [0, vmax]. speeds:
// the speeds observed at this step, or null to read them. Returns the vehicles that failed.
extern "C" int cs_drive(const char* ids, int n, const double* accel, const double* speeds,
                        double vmax, double dt) {
    int failed = 0;
    int i = 0;
    for (const std::string& vid : split(ids, n)) {
        try {
            const double v = speeds != nullptr ? speeds[i] : Vehicle::getSpeed(vid);
            Vehicle::setSpeed(vid, std::max(0.0, std::min(vmax, v + accel[i] * dt)));
        } catch (...) {
            ++failed;
        }
        ++i;
    }
    return failed;
}
