// The single-threaded C++ CS184 baseline that benchmarks/cpu_speed.py times warpcloth against.
//
// A reimplementation of the CS184/284A ClothSim homework's `Cloth::simulate` step, written for this project for
// timing. It is not CS184's code. It keeps the skeleton's data structures and a typical student solution's
// algorithm, and adds no optimisation that such a solution lacks, so that its ms/step stands for "a single-threaded
// C++ CS184 solution":
//   - `Vector3D` of doubles (CMU462's: `v / c` multiplies by 1 / c, `unit()` is `v / norm()`);
//   - `std::vector<PointMass>` and `std::vector<Spring>` holding PointMass pointers, built in CS184's order;
//   - per step: external forces, spring forces (bending 0.2 ks), Verlet, `build_spatial_map()` into an
//     `std::unordered_map<float, std::vector<PointMass *> *>` whose vectors are deleted and re-created every
//     step, `self_collide` mass by mass in place, the sphere and plane `collide` of every mass, then Provot spring
//     by spring in place.
// The semantics follow warpcloth's kernels/cs184_sequential.py (warpcloth.cs184.CS184Reference), so that the two can
// be compared state against state; floating-point order differs where CS184's code orders it otherwise.
//
// Usage: cs184_step PARAMS FRAMES [--warmup K] [--positions-in FILE] [--dump FILE]
//   PARAMS: a text file of "key value..." lines written by benchmarks/cs184_cpp.py from a scene (no JSON here).
//   Runs K untimed frames (default 1), then FRAMES timed frames; each frame's thread CPU time is measured on its own.
//   --positions-in: initial positions (text, N lines "x y z"), replacing the grid's own (a vertical cloth's random
//     z offsets come from a different RNG here than in warpcloth).
//   --dump: writes the final positions (text, N lines "x y z", %.17g).
// Prints "key value" lines: ms_per_step_median, ms_per_step_mean, ms_per_step_min, ms_per_step_max (thread CPU time
// of a frame / substeps), then mean_position x y z and lowest_y of the final state.

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <fstream>
#include <random>
#include <sstream>
#include <string>
#include <unordered_map>
#include <vector>

using namespace std;

// ---- CMU462 / CS184 Vector3D (the operators the homework code uses) ----

struct Vector3D {
  double x, y, z;
  Vector3D() : x(0.0), y(0.0), z(0.0) {}
  Vector3D(double x, double y, double z) : x(x), y(y), z(z) {}
  explicit Vector3D(double c) : x(c), y(c), z(c) {}

  Vector3D operator+(const Vector3D &v) const { return Vector3D(x + v.x, y + v.y, z + v.z); }
  Vector3D operator-(const Vector3D &v) const { return Vector3D(x - v.x, y - v.y, z - v.z); }
  Vector3D operator-() const { return Vector3D(-x, -y, -z); }
  Vector3D operator*(double c) const { return Vector3D(x * c, y * c, z * c); }
  Vector3D operator/(double c) const {
    const double rc = 1.0 / c;
    return Vector3D(rc * x, rc * y, rc * z);
  }
  void operator+=(const Vector3D &v) { x += v.x; y += v.y; z += v.z; }
  void operator-=(const Vector3D &v) { x -= v.x; y -= v.y; z -= v.z; }
  void operator*=(double c) { x *= c; y *= c; z *= c; }
  void operator/=(double c) { (*this) *= (1. / c); }

  double norm2() const { return x * x + y * y + z * z; }
  double norm() const { return sqrt(norm2()); }
  Vector3D unit() const { return (*this) / norm(); }
};

inline Vector3D operator*(double c, const Vector3D &v) { return Vector3D(c * v.x, c * v.y, c * v.z); }
inline double dot(const Vector3D &u, const Vector3D &v) { return u.x * v.x + u.y * v.y + u.z * v.z; }

// ---- the homework's classes ----

struct PointMass {
  PointMass(Vector3D position, bool pinned)
      : pinned(pinned), start_position(position), position(position), last_position(position) {}
  bool pinned;
  Vector3D start_position;
  Vector3D forces;
  Vector3D position;
  Vector3D last_position;
};

enum e_spring_type { STRUCTURAL = 0, SHEARING = 1, BENDING = 2 };

struct Spring {
  Spring(PointMass *a, PointMass *b, e_spring_type s) : spring_type(s), pm_a(a), pm_b(b) {
    rest_length = (pm_a->position - pm_b->position).norm();
  }
  double rest_length;
  e_spring_type spring_type;
  PointMass *pm_a;
  PointMass *pm_b;
};

struct ClothParameters {
  bool enable_structural_constraints, enable_shearing_constraints, enable_bending_constraints;
  double damping;  // percent per step
  double density;  // kg per square unit
  double ks;       // N per unit length
};

#define SURFACE_OFFSET 0.0001

struct CollisionObject {
  virtual void collide(PointMass &pm) = 0;
  virtual ~CollisionObject() {}
};

struct Sphere : public CollisionObject {
  Sphere(const Vector3D &origin, double radius, double friction)
      : origin(origin), radius(radius), friction(friction) {}
  void collide(PointMass &pm) override {
    Vector3D d = pm.position - origin;
    double dist = d.norm();
    // dist > 0 keeps unit() finite; warpcloth's reference has the same guard.
    if (dist < radius && dist > 0.0) {
      Vector3D tangent = origin + d.unit() * radius;
      Vector3D correction = tangent - pm.last_position;
      pm.position = pm.last_position + correction * (1.0 - friction);
    }
  }
  Vector3D origin;
  double radius, friction;
};

struct Plane : public CollisionObject {
  Plane(const Vector3D &point, const Vector3D &normal, double friction)
      : point(point), normal(normal.unit()), friction(friction) {}
  void collide(PointMass &pm) override {
    double now = dot(pm.position - point, normal);
    double last = dot(pm.last_position - point, normal);
    // Crossed (or touched) the plane this step; a mass exactly on it stays, as in warpcloth's reference.
    if (now != 0.0 && now * last <= 0.0) {
      double side = last < 0.0 ? -SURFACE_OFFSET : SURFACE_OFFSET;
      Vector3D tangent = pm.position - normal * (now - side);
      Vector3D correction = tangent - pm.last_position;
      pm.position = pm.last_position + correction * (1.0 - friction);
    }
  }
  Vector3D point, normal;
  double friction;
};

struct Cloth {
  double width, height;
  int num_width_points, num_height_points;
  double thickness;
  int orientation;  // 0 horizontal (xz-plane at y = 1), 1 vertical (xy-plane)
  vector<vector<int>> pinned;

  vector<PointMass> point_masses;
  vector<Spring> springs;
  unordered_map<float, vector<PointMass *> *> map;

  ~Cloth() {
    for (const auto &entry : map) delete entry.second;
  }

  // Positions as warpcloth.model.grid_positions: x / (nw - 1) * width along x, then y / (nh - 1) * height.
  void buildGrid(unsigned seed) {
    mt19937 rng(seed);
    uniform_real_distribution<double> offset(-0.001, 0.001);
    point_masses.reserve(num_width_points * num_height_points);  // Springs point into this vector.
    for (int y = 0; y < num_height_points; y++) {
      for (int x = 0; x < num_width_points; x++) {
        double u = num_width_points > 1 ? (double)x / (num_width_points - 1) * width : 0.0;
        double v = num_height_points > 1 ? (double)y / (num_height_points - 1) * height : 0.0;
        Vector3D pos = orientation == 0 ? Vector3D(u, 1.0, v) : Vector3D(u, v, offset(rng));
        bool pin = false;
        for (const vector<int> &xy : pinned) pin = pin || (xy[0] == x && xy[1] == y);
        point_masses.emplace_back(pos, pin);
      }
    }
  }

  PointMass *at(int x, int y) { return &point_masses[y * num_width_points + x]; }

  // CS184's order: per mass, structural left and above, shearing upper-left and upper-right, bending two left
  // and two above.
  void buildSprings() {
    for (int y = 0; y < num_height_points; y++) {
      for (int x = 0; x < num_width_points; x++) {
        PointMass *pm = at(x, y);
        if (x >= 1) springs.emplace_back(pm, at(x - 1, y), STRUCTURAL);
        if (y >= 1) springs.emplace_back(pm, at(x, y - 1), STRUCTURAL);
        if (x >= 1 && y >= 1) springs.emplace_back(pm, at(x - 1, y - 1), SHEARING);
        if (x + 1 < num_width_points && y >= 1) springs.emplace_back(pm, at(x + 1, y - 1), SHEARING);
        if (x >= 2) springs.emplace_back(pm, at(x - 2, y), BENDING);
        if (y >= 2) springs.emplace_back(pm, at(x, y - 2), BENDING);
      }
    }
  }

  void simulate(double frames_per_sec, double simulation_steps, ClothParameters *cp,
                vector<Vector3D> external_accelerations, vector<CollisionObject *> *collision_objects,
                bool self_collision) {
    double mass = width * height * cp->density / num_width_points / num_height_points;
    double delta_t = 1.0f / frames_per_sec / simulation_steps;

    // Part 2: forces.
    Vector3D external(0);
    for (const Vector3D &a : external_accelerations) external += mass * a;
    for (PointMass &pm : point_masses) pm.forces = external;

    for (Spring &s : springs) {
      double k;
      if (s.spring_type == STRUCTURAL) {
        if (!cp->enable_structural_constraints) continue;
        k = cp->ks;
      } else if (s.spring_type == SHEARING) {
        if (!cp->enable_shearing_constraints) continue;
        k = cp->ks;
      } else {
        if (!cp->enable_bending_constraints) continue;
        k = cp->ks * 0.2;
      }
      Vector3D dir = s.pm_b->position - s.pm_a->position;
      double length = dir.norm();
      if (length <= 0.0) continue;  // unit() of a zero vector; the reference skips it too
      Vector3D f = dir.unit() * (k * (length - s.rest_length));
      s.pm_a->forces += f;
      s.pm_b->forces -= f;
    }

    // Part 2: Verlet.
    double d = cp->damping / 100.0;
    for (PointMass &pm : point_masses) {
      if (pm.pinned) continue;
      Vector3D a = pm.forces / mass;
      Vector3D new_position = pm.position + (1.0 - d) * (pm.position - pm.last_position) + a * delta_t * delta_t;
      pm.last_position = pm.position;
      pm.position = new_position;
    }

    // Part 4: self-collision.
    if (self_collision) {
      build_spatial_map();
      for (PointMass &pm : point_masses) self_collide(pm, simulation_steps);
    }

    // Part 3: collisions. Every mass, pinned or not, as the homework loops (the reference skips pinned masses; a
    // pinned mass has position == last_position, so only one inside the sphere could differ: none in the scenes).
    for (PointMass &pm : point_masses)
      for (CollisionObject *co : *collision_objects) co->collide(pm);

    // Part 2: Provot, spring by spring in place (all springs, enabled or not, as the reference).
    for (Spring &s : springs) {
      Vector3D dir = s.pm_b->position - s.pm_a->position;
      double length = dir.norm();
      double limit = s.rest_length * 1.1;
      if (length <= limit) continue;
      Vector3D u = dir.unit();
      double excess = length - limit;
      if (s.pm_a->pinned && s.pm_b->pinned) continue;
      if (s.pm_a->pinned) {
        s.pm_b->position -= u * excess;
      } else if (s.pm_b->pinned) {
        s.pm_a->position += u * excess;
      } else {
        s.pm_a->position += u * (excess * 0.5);
        s.pm_b->position -= u * (excess * 0.5);
      }
    }
  }

  void build_spatial_map() {
    for (const auto &entry : map) delete entry.second;
    map.clear();
    for (PointMass &pm : point_masses) {
      float key = hash_position(pm.position);
      if (map.find(key) == map.end()) map[key] = new vector<PointMass *>();
      map[key]->push_back(&pm);
    }
  }

  void self_collide(PointMass &pm, double simulation_steps) {
    float key = hash_position(pm.position);
    auto it = map.find(key);
    if (it == map.end()) return;
    Vector3D correction(0);
    int count = 0;
    for (PointMass *other : *it->second) {
      if (other == &pm) continue;
      Vector3D d = pm.position - other->position;
      double dist = d.norm();
      if (dist < 2.0 * thickness && dist > 0.0) {
        correction += d.unit() * (2.0 * thickness - dist);
        count++;
      }
    }
    if (count > 0) pm.position += correction / count / simulation_steps;
  }

  // One float per box of 3 * width / nw by 3 * height / nh by the larger of the two. The key x + y nw + z nw nh
  // tells boxes apart while |x| < nw / 2 and |y| < nh / 2 (box indices of a unit cloth stay within about +-17 of
  // 0 at 50 x 50), so a bucket holds exactly the masses of one box, as in the reference.
  float hash_position(Vector3D pos) {
    double w = 3.0 * width / num_width_points;
    double h = 3.0 * height / num_height_points;
    double t = max(w, h);
    double bx = floor(pos.x / w), by = floor(pos.y / h), bz = floor(pos.z / t);
    return (float)(bx + by * num_width_points + bz * num_width_points * num_height_points);
  }
};

// ---- the benchmark driver ----

static double thread_cpu_seconds() {
  timespec ts;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return ts.tv_sec + ts.tv_nsec * 1e-9;
}

static void fail(const string &message) {
  fprintf(stderr, "cs184_step: %s\n", message.c_str());
  exit(2);
}

int main(int argc, char **argv) {
  if (argc < 3) fail("usage: cs184_step PARAMS FRAMES [--warmup K] [--positions-in FILE] [--dump FILE]");
  int frames = atoi(argv[2]);
  int warmup = 1;
  string positions_in, dump;
  for (int i = 3; i + 1 < argc; i += 2) {
    if (!strcmp(argv[i], "--warmup")) warmup = atoi(argv[i + 1]);
    else if (!strcmp(argv[i], "--positions-in")) positions_in = argv[i + 1];
    else if (!strcmp(argv[i], "--dump")) dump = argv[i + 1];
    else fail(string("unknown option ") + argv[i]);
  }

  Cloth cloth;
  ClothParameters cp{true, true, true, 0.2, 150.0, 5000.0};
  double frames_per_sec = 90.0, simulation_steps = 30.0;
  vector<Vector3D> external_accelerations{Vector3D(0, -9.8, 0)};
  vector<CollisionObject *> objects;
  bool self_collision = true;
  unsigned seed = 0;

  ifstream in(argv[1]);
  if (!in) fail(string("cannot read ") + argv[1]);
  string line;
  while (getline(in, line)) {
    istringstream ls(line);
    string key;
    if (!(ls >> key)) continue;
    if (key == "width") ls >> cloth.width;
    else if (key == "height") ls >> cloth.height;
    else if (key == "num_width_points") ls >> cloth.num_width_points;
    else if (key == "num_height_points") ls >> cloth.num_height_points;
    else if (key == "thickness") ls >> cloth.thickness;
    else if (key == "orientation") ls >> cloth.orientation;
    else if (key == "enable_structural") ls >> cp.enable_structural_constraints;
    else if (key == "enable_shearing") ls >> cp.enable_shearing_constraints;
    else if (key == "enable_bending") ls >> cp.enable_bending_constraints;
    else if (key == "damping") ls >> cp.damping;
    else if (key == "density") ls >> cp.density;
    else if (key == "ks") ls >> cp.ks;
    else if (key == "pinned") {
      int x, y;
      while (ls >> x >> y) cloth.pinned.push_back({x, y});
    } else if (key == "frames_per_sec") ls >> frames_per_sec;
    else if (key == "simulation_steps") ls >> simulation_steps;
    else if (key == "gravity") ls >> external_accelerations[0].x >> external_accelerations[0].y >>
                                  external_accelerations[0].z;
    else if (key == "self_collision") ls >> self_collision;
    else if (key == "seed") ls >> seed;
    else if (key == "sphere") {
      Vector3D o;
      double r, f;
      ls >> o.x >> o.y >> o.z >> r >> f;
      objects.push_back(new Sphere(o, r, f));
    } else if (key == "plane") {
      Vector3D p, n;
      double f;
      ls >> p.x >> p.y >> p.z >> n.x >> n.y >> n.z >> f;
      objects.push_back(new Plane(p, n, f));
    } else fail("unknown parameter " + key);
    if (ls.fail() && key != "pinned") fail("bad value for " + key);
  }

  cloth.buildGrid(seed);
  if (!positions_in.empty()) {
    ifstream pin(positions_in);
    for (PointMass &pm : cloth.point_masses) {
      if (!(pin >> pm.position.x >> pm.position.y >> pm.position.z)) fail("short positions file " + positions_in);
      pm.start_position = pm.last_position = pm.position;
    }
  }
  cloth.buildSprings();

  auto frame = [&]() {
    for (int s = 0; s < (int)simulation_steps; s++)
      cloth.simulate(frames_per_sec, simulation_steps, &cp, external_accelerations, &objects, self_collision);
  };
  for (int f = 0; f < warmup; f++) frame();
  vector<double> ms(frames);
  for (int f = 0; f < frames; f++) {
    double t0 = thread_cpu_seconds();
    frame();
    ms[f] = (thread_cpu_seconds() - t0) * 1e3 / simulation_steps;
  }

  if (frames > 0) {
    vector<double> sorted = ms;
    sort(sorted.begin(), sorted.end());
    double median = frames % 2 ? sorted[frames / 2] : 0.5 * (sorted[frames / 2 - 1] + sorted[frames / 2]);
    double mean = 0.0;
    for (double v : ms) mean += v;
    mean /= frames;
    printf("ms_per_step_median %.6f\nms_per_step_mean %.6f\n", median, mean);
    printf("ms_per_step_min %.6f\nms_per_step_max %.6f\n", sorted.front(), sorted.back());
  }
  Vector3D mean_position;
  double lowest = INFINITY;
  for (const PointMass &pm : cloth.point_masses) {
    mean_position += pm.position;
    lowest = min(lowest, pm.position.y);
  }
  mean_position /= (double)cloth.point_masses.size();
  printf("mean_position %.17g %.17g %.17g\nlowest_y %.17g\n", mean_position.x, mean_position.y, mean_position.z,
         lowest);

  if (!dump.empty()) {
    FILE *out = fopen(dump.c_str(), "w");
    if (!out) fail("cannot write " + dump);
    for (const PointMass &pm : cloth.point_masses)
      fprintf(out, "%.17g %.17g %.17g\n", pm.position.x, pm.position.y, pm.position.z);
    fclose(out);
  }
  for (CollisionObject *co : objects) delete co;
  return 0;
}
