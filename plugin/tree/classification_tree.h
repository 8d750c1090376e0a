/*
    classification_tree.h -- the classification description of a figure of
    one or more vector-defined surfaces (Gusyatin and Semikin, 2008): the
    octree of domains, each domain's L_surf (the surfaces, and their
    parameter pieces, inside it), and what the per-domain iteration starts
    from. tree_builder.h makes it, stage by stage.

    The result is kept in flat arrays (nodes, domains, pieces, piece indices)
    so that another implementation of the per-domain iteration (Dr.Jit, a
    GPU) can read it as it is.
*/

#pragma once

#include "surfaces/surface.h"

#include <stdexcept>
#include <vector>

namespace vecsurf {

struct Box {
    Vec3 lo, hi;
    Vec3 center() const { return (lo + hi) * 0.5; }
    Vec3 extent() const { return hi - lo; }
    Box expanded(double m) const { return { lo - Vec3(m, m, m), hi + Vec3(m, m, m) }; }
    bool contains(const Vec3 &p) const {
        return p.x >= lo.x && p.x <= hi.x && p.y >= lo.y && p.y <= hi.y &&
               p.z >= lo.z && p.z <= hi.z;
    }
    bool overlaps(const Box &b) const {
        return lo.x < b.hi.x && b.lo.x < hi.x && lo.y < b.hi.y && b.lo.y < hi.y &&
               lo.z < b.hi.z && b.lo.z < hi.z;
    }
};

inline Box join(const Box &a, const Box &b) {
    Box r;
    for (int k = 0; k < 3; ++k) {
        r.lo[k] = std::min(a.lo[k], b.lo[k]);
        r.hi[k] = std::max(a.hi[k], b.hi[k]);
    }
    return r;
}

/// A box in single precision, rounded outwards.
struct Boxf {
    float lo[3], hi[3];
    Boxf() = default;
    explicit Boxf(const Box &b) {
        for (int a = 0; a < 3; ++a) {
            lo[a] = round_down(b.lo[a]);
            hi[a] = round_up(b.hi[a]);
        }
    }
    operator Box() const { return { Vec3(lo[0], lo[1], lo[2]), Vec3(hi[0], hi[1], hi[2]) }; }
};

/// When a domain is split into its 8 children.
enum class SplitCriterion : uint8_t {
    Extrema,        ///< the paper: p_x OR p_y OR p_z
    ExtremaNormals  ///< the paper's, OR the normals spread wider than a cone
};

struct TreeParameters {
    double gamma = std::ldexp(1.0, -10);  ///< angular error of the system (rad)
    double min_distance = 0;              ///< L_min, world units (> 0)
    int max_depth = 10;
    bool neighbors = true;
    SplitCriterion split = SplitCriterion::ExtremaNormals;
    double max_normal_angle = 0.25;       ///< cone half-angle (rad) for ExtremaNormals
    uint64_t max_samples = 1ull << 24;
    /// When min_distance was not given: raise it until the samples fit this
    /// budget (0: no budget). Hits do not depend on it, only the tree's detail.
    uint64_t default_sample_budget = 0;
    int threads = 0;                      ///< 0: all hardware threads
};

/// A node of the octree: a domain D_i (1), its children L_ch by index. The
/// box is implied: the root's, halved along the path (see child_box).
struct Node {
    int32_t first_child = -1;  ///< 8 consecutive children, or -1 for a leaf
    int32_t domain = -1;       ///< first of the leaf's Tree::domains, if it holds the surface
    uint32_t domain_count = 0; ///< how many (one per surface of its L_surf)
    uint32_t depth = 0;
};

/// One connected piece of the surface inside a leaf: a parameter rectangle
/// (unwrapped, so it may cross a seam), its linearization at the centre,
/// and conservative bounds used to reject rays before iterating.
constexpr uint8_t NoPole = 255;
constexpr uint32_t NoCap = (1u << 21) - 1;

struct Piece {
    uint32_t surface;                   ///< which surface of the figure
    uint32_t cap : 21;                  ///< the convex cap (Tree::caps) its rectangle lies in, or NoCap
    uint32_t twice_differentiable : 1;  ///< the enclosures of F'' below are finite
    /// n0 . F'' is definite over the rectangle (a convex or concave piece):
    /// the iteration's tangent-plane proof is worth trying (a saddle fails it)
    uint32_t one_sided : 1;
    /// The rectangle is not wholly inside its face's trim (docs/cad.md): a
    /// root counts only where Surface::in_trim accepts it
    uint32_t trimmed : 1;
    uint32_t pole : 8;                  ///< the collapsed edge its rectangle reaches (Surface::Edge), or NoPole
    double u0, u1, v0, v1;      ///< parameter rectangle of the piece
    Vec3 pc, fu, fv;            ///< F, F_u, F_v at the centre (cu, cv)
    Vec3f fuu, fuv, fvv;        ///< with these, a Taylor model of F for the seeds
    Vec3f n0;                   ///< mean unit normal (zero if undefined)
    float h0, h1;               ///< n0 . F over the piece (an enclosure)
    Boxf aabb;                  ///< F over the piece's rectangle (an enclosure)
    /// Enclosures of F_uu, F_uv, F_vv over the rectangle, coordinate by
    /// coordinate (lo, hi), for the certificates of the iteration; the whole
    /// line where F is not twice differentiable there (abs, min, max)
    Vec3f uu_lo, uu_hi, uv_lo, uv_hi, vv_lo, vv_hi;
    /// The rectangle's centre, the first seed
    double cu() const { return 0.5 * (u0 + u1); }
    double cv() const { return 0.5 * (v0 + v1); }
    /// F, F_u, F_v of the Taylor model at (cu + du, cv + dv).
    SurfacePoint taylor(double du, double dv) const {
        const Vec3 uu(fuu), uv(fuv), vv(fvv);
        return { pc + fu * du + fv * dv + (uu * (du * du) + uv * (2.0 * du * dv) + vv * (dv * dv)) * 0.5,
                 fu + uu * du + uv * dv, fv + uv * du + vv * dv };
    }
};

/// Child c (bit a set: upper half along axis a) of a box split through its centre.
inline Box child_box(const Box &b, int c) {
    Vec3 m = b.center();
    Box r;
    for (int a = 0; a < 3; ++a) {
        bool upper = (c >> a) & 1;
        r.lo[a] = upper ? m[a] : b.lo[a];
        r.hi[a] = upper ? b.hi[a] : m[a];
    }
    return r;
}

/**
 * A convex cap (convex_caps.h): a parameter rectangle H of one surface whose
 * image lies on one side of the tangent plane at each of its points, up to
 * `excess`: bend N(r) . (F(x) - F(r)) >= -excess for r, x in H, N = F_u x
 * F_v. A ray that keeps to the other side of one of those planes while it is
 * inside `box` meets none of H; every piece whose rectangle lies in H is done
 * with for that ray by one test.
 */
struct ConvexCap {
    float u0, u1, v0, v1;   ///< H (rounded inwards: a part of the rectangle certified)
    Boxf box;               ///< F over H (an enclosure)
    float excess;           ///< >= 0, in units of |N| times length
    int8_t bend;            ///< -1: below its tangent planes (against N), +1: above, 0: flat (both)
};

enum DomainFlags : uint8_t {
    HoldsSamples = 1,   ///< samples of (10) fell into it
    AddedByNeighbor = 2, ///< holds the surface through face-neighbour inclusion
    AtMaxDepth = 4       ///< wanted to split, stopped by max_depth
};

/// A leaf domain and one surface of its L_surf: one Embree primitive. A leaf
/// holding pieces of several surfaces is several consecutive Domains (one per
/// surface), so that a hit names its surface through its primitive.
struct Domain {
    Box box;
    uint32_t node;
    uint32_t surface;
    uint32_t piece_begin, piece_count;  ///< range of Tree::piece_index
    uint8_t flags;
};

struct TreeStats {
    uint64_t samples = 0, samples_u = 0, samples_v = 0;  ///< u, v: of the first surface
    uint64_t surfaces = 0;
    double dp = 0, du = 0, dv = 0, denominator = 0, min_distance = 0;  ///< dp: the smallest
    int depth = 0;
    uint64_t nodes = 0, leaves = 0, surface_leaves = 0, neighbor_leaves = 0,
             max_depth_leaves = 0, pieces = 0,
             caps = 0, capped_pieces = 0;  ///< convex caps, and the pieces that lie in one
    double build_seconds = 0;
    /// step, sampling, extrema, octree, pieces, neighbours, convex caps
    double stage_seconds[7] = { 0, 0, 0, 0, 0, 0, 0 };
    uint64_t memory_bytes = 0;
};

struct Tree {
    Box root;                         ///< the root domain: the padded bounding box
    std::vector<Node> nodes;          ///< nodes[0] is the root
    std::vector<Domain> domains;      ///< surface leaves, the Embree primitives
    std::vector<Piece> pieces;
    std::vector<uint32_t> piece_index;
    std::vector<ConvexCap> caps;      ///< what Piece::cap names
    double margin = 0;                ///< L_min * gamma: bound on the gap between samples
    double scale = 1;                 ///< size of the root domain
    TreeStats stats;

    /// Bounds of what domain `d` can report: its box (with the margin)
    /// intersected with the bounds of its pieces (the Embree primitive's box).
    std::vector<Boxf> bounds;

    Box primitive_bounds(size_t d) const { return Box(bounds[d]); }

    uint64_t memory_bytes() const {
        return sizeof(Tree) + nodes.size() * sizeof(Node) + domains.size() * sizeof(Domain) +
               pieces.size() * sizeof(Piece) + piece_index.size() * sizeof(uint32_t) +
               caps.size() * sizeof(ConvexCap) +
               bounds.size() * sizeof(Boxf);
    }
};

struct TreeError : std::runtime_error {
    using std::runtime_error::runtime_error;
};

} // namespace vecsurf
