// Per-element math shared by the CPU and CUDA kernels, so both devices compute the same float
// operations in the same order as rlwg/ops/reference.py (docs/conventions.md: pixel centres at integer
// coordinates, nearest = floor(u + 0.5), the DTRI validity rules).
#pragma once

#include <math.h>

#ifdef __CUDACC__
#define RLWG_HD __host__ __device__ __forceinline__
#else
#define RLWG_HD inline
#endif

namespace rlwg {

RLWG_HD float rfloor(float x) { return floorf(x); }
RLWG_HD double rfloor(double x) { return floor(x); }
RLWG_HD float rabs(float x) { return fabsf(x); }
RLWG_HD double rabs(double x) { return fabs(x); }
RLWG_HD float rsqrt_(float x) { return sqrtf(x); }
RLWG_HD double rsqrt_(double x) { return sqrt(x); }
RLWG_HD float ratan2(float y, float x) { return atan2f(y, x); }
RLWG_HD double ratan2(double y, double x) { return atan2(y, x); }

// Layout of the per-pair camera parameters: R (row-major 9), t (3), source fx fy cx cy,
// target fx fy cx cy.
constexpr int kPairParams = 20;
constexpr int kFx = 12, kFy = 13, kCx = 14, kCy = 15, kFxT = 16, kFyT = 17, kCxT = 18, kCyT = 19;

// Valid z-depth: > 0 and finite (NaN fails both comparisons).
template <typename T>
RLWG_HD bool depth_ok(T d) {
  return d > T(0) && d < T(INFINITY);
}

// Where one source pixel lands in the target image: the sample's row and column (the top-left tap for
// bilinear), the bilinear weights of the +1 neighbours and the expected depth z'.
template <typename T>
struct DtriSample {
  int r, c;
  T au, av, z;
};

// Normalised source-camera coordinates of column j and row i (X = xn * d, Y = yn * d): shared by
// every pixel of a column / row, so a kernel can compute each once.
template <typename T>
RLWG_HD T dtri_xn(int j, const T* p) {
  return (T(j) - p[kCx]) / p[kFx];
}
template <typename T>
RLWG_HD T dtri_yn(int i, const T* p) {
  return (T(i) - p[kCy]) / p[kFy];
}

// The projection half of the DTRI test for a source pixel of depth d at normalised coordinates
// (xn, yn): false when the pixel is invalid before any target depth is read (bad source depth,
// behind the camera, off the image).
template <typename T>
RLWG_HD bool dtri_project(T d, T xn, T yn, const T* p, int H, int W, T min_depth, bool bilinear,
                          DtriSample<T>& q) {
  if (!depth_ok(d)) return false;
  const T X = xn * d;
  const T Y = yn * d;
  const T Z = d;
  const T Xt = p[0] * X + p[1] * Y + p[2] * Z + p[9];
  const T Yt = p[3] * X + p[4] * Y + p[5] * Z + p[10];
  const T z = p[6] * X + p[7] * Y + p[8] * Z + p[11];  // expected depth z'
  if (!(z > min_depth)) return false;
  const T u = p[kFxT] * (Xt / z) + p[kCxT];
  const T v = p[kFyT] * (Yt / z) + p[kCyT];
  q.z = z;
  if (!bilinear) {
    const T uf = rfloor(u + T(0.5)), vf = rfloor(v + T(0.5));
    // The float range test comes before the int cast: far-away projections would overflow it.
    if (!(uf >= T(0) && uf < T(W) && vf >= T(0) && vf < T(H))) return false;
    q.r = int(vf);
    q.c = int(uf);
    q.au = q.av = T(0);
  } else {
    const T u0 = rfloor(u), v0 = rfloor(v);
    if (!(u0 >= T(0) && u0 + T(1) < T(W) && v0 >= T(0) && v0 + T(1) < T(H))) return false;
    q.r = int(v0);
    q.c = int(u0);
    q.au = u - u0;
    q.av = v - v0;
  }
  return true;
}

// The sampling half: 3 = inlier, 1 = valid outlier, 0 = invalid target depth. `load(row, col)` reads
// the target depth in the arithmetic type T.
template <typename T, typename Load>
RLWG_HD int dtri_test(const DtriSample<T>& q, T gamma, bool bilinear, const Load& load) {
  T s;
  if (!bilinear) {
    s = load(q.r, q.c);
    if (!depth_ok(s)) return 0;
  } else {
    const T t00 = load(q.r, q.c), t01 = load(q.r, q.c + 1), t10 = load(q.r + 1, q.c), t11 = load(q.r + 1, q.c + 1);
    if (!(depth_ok(t00) && depth_ok(t01) && depth_ok(t10) && depth_ok(t11))) return 0;
    const T top = t00 + q.au * (t01 - t00);
    const T bottom = t10 + q.au * (t11 - t10);
    s = top + q.av * (bottom - top);
  }
  return rabs(s - q.z) / q.z < gamma ? 3 : 1;
}

// One source pixel (row i, column j) of the DTRI test. Returns a bit mask: 1 = valid, 2 = inlier.
template <typename T, typename Load>
RLWG_HD int dtri_pixel(T d, int i, int j, const T* p, int H, int W, T gamma, T min_depth, bool bilinear,
                       const Load& load) {
  DtriSample<T> q;
  if (!depth_ok(d)) return 0;  // before the two divisions of dtri_xn / dtri_yn
  return dtri_project(d, dtri_xn(j, p), dtri_yn(i, p), p, H, W, min_depth, bilinear, q)
             ? dtri_test(q, gamma, bilinear, load)
             : 0;
}

// Geodesic angle of A @ B^T for row-major 3x3 A, B: atan2(|axis part|, trace part), accurate near
// 0 and pi where acos((tr - 1) / 2) is not. NaN when any entry of A or B is NaN or inf (no rotation
// has an angle then; inf alone can give a finite atan2), decided here in registers so that callers
// need no separate pass over the inputs.
template <typename T>
RLWG_HD T so3_angle(const T* a, const T* b) {
  T poison = T(0);  // x - x is 0 for a finite x and NaN for NaN and +-inf (IEEE, no fast math)
#pragma unroll
  for (int i = 0; i < 9; ++i) poison += (a[i] - a[i]) + (b[i] - b[i]);
  // M_rc = sum_k a[r][k] * b[c][k]
  auto m = [&](int r, int c) { return a[3 * r] * b[3 * c] + a[3 * r + 1] * b[3 * c + 1] + a[3 * r + 2] * b[3 * c + 2]; };
  const T wx = m(2, 1) - m(1, 2);
  const T wy = m(0, 2) - m(2, 0);
  const T wz = m(1, 0) - m(0, 1);
  const T s = rsqrt_(wx * wx + wy * wy + wz * wz) * T(0.5);  // sin(theta)
  const T c = (m(0, 0) + m(1, 1) + m(2, 2) - T(1)) * T(0.5);  // cos(theta)
  return ratan2(s, c) + poison;
}

}  // namespace rlwg
