// Refining what the camera sees, tile by tile, like Potree: the hierarchy's finest tiles
// (HierarchyInfo.analysis.tiles with points on the finest level) that meet the view frustum get
// the coarsest level whose point spacing on screen is at most `spacingPx`, so that tiles near the
// camera are finer; tiles outside the frustum get none; and while the points planned exceed the
// budget the farthest tile is coarsened by a level. Each tile then streams its levels as a region
// stream (StreamLevelsRequest.region = the tile's box).
import * as THREE from "three";

const vector = (v) => new THREE.Vector3(v?.x ?? 0, v?.y ?? 0, v?.z ?? 0);

// The finest tiles of a hierarchy's info: { key, box (the proto box, for the request), bounds
// (THREE.Box3 of its points), finestPoints }. Empty for an untiled hierarchy.
export function leafTiles(info) {
  const last = info.levels.length - 1;
  return (info.analysis?.tiles ?? [])
    .filter((t) => Number(t.points[last] ?? 0n) > 0)
    .map((t) => ({
      key: `${t.depth}/${t.x}/${t.y}/${t.z}`,
      box: t.box,
      bounds: new THREE.Box3(vector(t.bounds?.min), vector(t.bounds?.max)),
      finestPoints: Number(t.points[last]),
    }));
}

// Level per tile key (-1: not drawn). `pixelScale`: pixels per view unit at distance 1.
export function planTiles(tiles, { camera, levelPoints, diagonal, pixelScale, spacingPx, budget }) {
  const last = levelPoints.length - 1;
  const frustum = new THREE.Frustum().setFromProjectionMatrix(
    new THREE.Matrix4().multiplyMatrices(camera.projectionMatrix, camera.matrixWorldInverse),
  );
  const planned = tiles.map((tile) => {
    if (!frustum.intersectsBox(tile.bounds)) return { tile, level: -1, distance: Infinity };
    const distance = Math.max(tile.bounds.distanceToPoint(camera.position), 1e-6 * diagonal);
    let level = 0;
    while (level < last && ((diagonal / Math.sqrt(levelPoints[level])) * pixelScale) / distance > spacingPx) level++;
    return { tile, level, distance };
  });
  const pointsOf = (p) => (p.level < 0 ? 0 : (p.tile.finestPoints * levelPoints[p.level]) / levelPoints[last]);
  let total = planned.reduce((sum, p) => sum + pointsOf(p), 0);
  const byDistance = planned.filter((p) => p.level >= 0).sort((a, b) => b.distance - a.distance);
  while (total > budget) {
    const farthest = byDistance.find((p) => p.level > 0);
    if (!farthest) break;
    total -= pointsOf(farthest);
    farthest.level--;
    total += pointsOf(farthest);
    // The next one coarsened is the farthest again, unless it is at level 0.
  }
  return new Map(planned.map((p) => [p.tile.key, p.level]));
}
