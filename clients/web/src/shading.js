// How points are drawn. Splats of world-space size (so coarse levels look filled too), coloured by
// one of three shadings:
//   edl     eye-dome lighting (Potree's default): a uniform colour darkened where a pixel lies
//           behind its neighbours on screen, from the depth buffer alone. Per-point normals play no
//           part, so the finest level of a dense scan, whose covariance normals are noisy, reads
//           as a surface rather than as speckle, and every finer level shows more of it.
//   normals a light on each splat's normal (what the viewer drew before EDL).
//   colour  the points' own colours with EDL, where the level carries a colour attribute (a
//           geometry attribute "color", 3 floats in 0..1; the shading falls back to edl without).
import * as THREE from "three";

export const shadings = ["edl", "normals", "colour"];

const base = new THREE.Color(0.85, 0.78, 0.62);

// With `oriented` 1 each splat is a disc in its point's tangent plane as far as depth goes
// (gl_FragDepth from the normal): overlapping discs of a smooth surface then meet at nearly the
// same depth, and EDL shows the surface rather than a faint dot pattern of disc edges. On a scan's
// finest level the covariance normals are noisy and so are those depths (the Igea stand-in's
// level 4 measured 37 against 29 flat, in the browser test's speckle measure), so the viewer
// leaves it 0 (screen-facing discs) unless asked (&orient=1).
export function createPointMaterial() {
  return new THREE.ShaderMaterial({
    uniforms: {
      size: { value: 0.01 },
      scale: { value: 1 },
      lit: { value: 0 },
      oriented: { value: 1 },
      base: { value: base },
    },
    vertexShader: `
      uniform float size;
      uniform float scale;
      uniform vec3 base;
      varying vec3 viewNormal;
      varying vec3 viewPosition;
      varying float halfSize;
      varying vec3 colour;
      void main() {
        vec4 mv = modelViewMatrix * vec4(position, 1.0);
        viewNormal = normalize(normalMatrix * normal);
        viewPosition = mv.xyz;
      #ifdef USE_COLOR
        colour = color.rgb;
      #else
        colour = base;
      #endif
        gl_Position = projectionMatrix * mv;
        gl_PointSize = clamp(size * scale / -mv.z, 1.5, 64.0);
        halfSize = 0.5 * gl_PointSize * -mv.z / scale; // the sprite's half width in view units
      }`,
    fragmentShader: `
      uniform float lit;
      uniform float oriented;
      uniform mat4 projectionMatrix;
      varying vec3 viewNormal;
      varying vec3 viewPosition;
      varying float halfSize;
      varying vec3 colour;
      void main() {
        vec2 c = gl_PointCoord * 2.0 - 1.0;
        if (dot(c, c) > 1.0) discard;
        vec3 n = normalize(viewNormal);
        vec2 d = vec2(c.x, -c.y) * halfSize;
        // The tangent plane's depth at this pixel, its slope bounded at grazing normals.
        float nz = n.z >= 0.0 ? max(n.z, 0.25) : min(n.z, -0.25);
        float dz = oriented * -(n.x * d.x + n.y * d.y) / nz;
        vec4 clip = projectionMatrix * vec4(viewPosition.xy + d, viewPosition.z + dz, 1.0);
        gl_FragDepth = 0.5 * clip.z / clip.w + 0.5;
        float light = abs(dot(n, normalize(vec3(0.35, 0.55, 1.0))));
        gl_FragColor = vec4(colour * mix(1.0, 0.35 + 0.65 * light, lit), 1.0);
      }`,
  });
}

// Potree's EDL pass: for each pixel, the mean over 8 neighbours at `radius` pixels of how much
// nearer they are (in log2 of view depth); shade = exp(-300 * strength * that). Background pixels
// next to points count as far behind them: a dark outline. Unlike Potree's few-pixel points, our
// splats are large and overlap, so a step of up to `splat` (world units, splatStep times the
// splat size) is not shaded: without that, each disc's rim drew a circle, clearly so zoomed in
// (the Igea stand-in's level 4 zoomed in: speckle 27.8 without, 9.5 with half a splat).
function createEdlMaterial(colour, depth) {
  return new THREE.ShaderMaterial({
    uniforms: {
      colour: { value: colour },
      depth: { value: depth },
      near: { value: 0.1 },
      far: { value: 100 },
      texel: { value: new THREE.Vector2(1, 1) },
      radius: { value: 1.4 },
      strength: { value: 1.0 },
      background: { value: new THREE.Vector3() },
      splat: { value: 0 },
    },
    vertexShader: `
      varying vec2 vUv;
      void main() { vUv = uv; gl_Position = vec4(position.xy, 0.0, 1.0); }`,
    fragmentShader: `
      uniform sampler2D colour;
      uniform sampler2D depth;
      uniform float near;
      uniform float far;
      uniform vec2 texel;
      uniform float radius;
      uniform float strength;
      uniform vec3 background;
      uniform float splat;
      varying vec2 vUv;
      // log2 of the view depth at uv; 0 for background.
      float logDepth(vec2 uv) {
        float d = texture2D(depth, uv).x;
        if (d >= 1.0) return 0.0;
        float z = 2.0 * d - 1.0;
        return log2(2.0 * near * far / (far + near - z * (far - near)));
      }
      void main() {
        float centre = logDepth(vUv);
        // Depth steps up to a splat's size are where overlapping discs of one surface meet, not
        // where the surface folds: not shaded (log2 of 1 + size / depth, about 1.44 size / depth).
        float step = centre == 0.0 ? 0.0 : 1.4427 * splat / exp2(centre);
        float sum = 0.0;
        for (int i = 0; i < 8; i++) {
          float a = float(i) * 0.78539816;
          float neighbour = logDepth(vUv + radius * texel * vec2(cos(a), sin(a)));
          if (neighbour != 0.0) sum += centre == 0.0 ? 100.0 : max(0.0, centre - neighbour - step);
        }
        float shade = exp(-(sum / 8.0) * 300.0 * strength);
        vec3 c = centre == 0.0 ? background : texture2D(colour, vUv).rgb;
        gl_FragColor = vec4(c * shade, 1.0);
      }`,
    depthTest: false,
    depthWrite: false,
  });
}

// Draws `scene` through `camera` with the shading asked for: straight to the canvas for normals,
// else into an offscreen colour and depth target, then through the EDL pass.
// `background`: the canvas's clear colour as 0..255 sRGB, drawn as it is (the offscreen target
// holds the clear colour in linear values).
export class PointRenderer {
  constructor(renderer, material, background) {
    this.renderer = renderer;
    this.material = material;
    this.shading = "edl";
    this.orientation = 0; // 0..1: how far splats take their tangent plane's depth
    this.splatStep = 0.5; // depth steps under this many splat sizes are not shaded
    this.target = new THREE.WebGLRenderTarget(1, 1, { depthTexture: new THREE.DepthTexture(1, 1) });
    this.target.depthTexture.type = THREE.UnsignedIntType;
    this.edl = createEdlMaterial(this.target.texture, this.target.depthTexture);
    this.edl.uniforms.background.value.set(...background.map((c) => c / 255));
    this.quad = new THREE.Mesh(new THREE.PlaneGeometry(2, 2), this.edl);
    this.quad.frustumCulled = false;
    this.quadScene = new THREE.Scene().add(this.quad);
    this.quadCamera = new THREE.OrthographicCamera();
  }

  setSize(width, height) {
    this.target.setSize(width, height);
    this.edl.uniforms.texel.value.set(1 / width, 1 / height);
  }

  // Which shading a level gets: colour only where it has colours.
  effective(geometry) {
    return this.shading === "colour" && !geometry.hasAttribute("color") ? "edl" : this.shading;
  }

  render(scene, camera, geometry) {
    const shading = this.effective(geometry);
    const colours = shading === "colour";
    if (this.material.vertexColors !== colours) {
      this.material.vertexColors = colours;
      this.material.needsUpdate = true;
    }
    this.material.uniforms.lit.value = shading === "normals" ? 1 : 0;
    this.material.uniforms.oriented.value = geometry.userData.hasNormals === false ? 0 : this.orientation;
    if (shading === "normals") {
      this.renderer.setRenderTarget(null);
      this.renderer.render(scene, camera);
      return;
    }
    this.edl.uniforms.splat.value = this.material.uniforms.size.value * this.splatStep;
    this.edl.uniforms.near.value = camera.near;
    this.edl.uniforms.far.value = camera.far;
    this.renderer.setRenderTarget(this.target);
    this.renderer.render(scene, camera);
    this.renderer.setRenderTarget(null);
    this.renderer.render(this.quadScene, this.quadCamera);
  }
}
