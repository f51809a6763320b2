// The 3-D view of a tabletop scene (three.js, shipped beside this file): the table and its
// workspace edge, the cubes and the gripper drawn from the scene's state, a batch of plans as 3-D
// lines (blue -> red over time; colliding plans tinted dark, the executed one thick), the
// unconditional batch faint behind a steered one, the stroke where the server lifted it, and
// orbit / top / side cameras. A drag on the table draws a stroke on it (the server lifts it by the
// scene's rule); a click on the table moves the gripper there at its height. Right-drag orbits,
// the wheel zooms. Everything is in scene units (metres, z up).
import * as THREE from "./three.min.js";

const UP = new THREE.Vector3(0, 0, 1);
const CLICK_PX = 4;

function timeColor(t) { return new THREE.Color(t, 0, 1 - t); }

function disposeGroup(group) {
  for (const o of [...group.children]) {
    group.remove(o);
    o.traverse((x) => { if (x.geometry) x.geometry.dispose(); if (x.material) x.material.dispose(); });
  }
}

// A polyline of (x, y, z) points with per-vertex colours.
function polyline(points, colors, opacity) {
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.Float32BufferAttribute(points.flatMap((p) => [p[0], p[1], p[2]]), 3));
  g.setAttribute("color", new THREE.Float32BufferAttribute(colors.flatMap((c) => [c.r, c.g, c.b]), 3));
  const m = new THREE.LineBasicMaterial({ vertexColors: true, transparent: opacity < 1, opacity });
  return new THREE.Line(g, m);
}

// A tube along the points (a line WebGL draws wider than one pixel).
function tube(points, radius, color, opacity = 1) {
  const curve = new THREE.CatmullRomCurve3(points.map((p) => new THREE.Vector3(p[0], p[1], p[2])), false, "centripetal");
  const g = new THREE.TubeGeometry(curve, Math.max(8, points.length * 3), radius, 6, false);
  return new THREE.Mesh(g, new THREE.MeshBasicMaterial({ color, transparent: opacity < 1, opacity }));
}

export function createView3D(container, scene, handlers = {}) {
  const spec = scene.view3d;
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  const width = container.clientWidth || 600, height = Math.round(width * 0.75);
  renderer.setSize(width, height);
  renderer.setClearColor(0xf4f1ea);
  container.replaceChildren(renderer.domElement);
  renderer.domElement.setAttribute("aria-label", "3-D scene");

  const world = new THREE.Scene();
  world.add(new THREE.AmbientLight(0xffffff, 0.75));
  const sun = new THREE.DirectionalLight(0xffffff, 0.9);
  sun.position.set(0.4, -0.6, 1.2);
  world.add(sun);

  const half = spec.table_half;
  const camera = new THREE.PerspectiveCamera(40, width / height, 0.01, 20);
  camera.up.copy(UP);
  const controls = new THREE.OrbitControls(camera, renderer.domElement);
  controls.mouseButtons = { LEFT: null, MIDDLE: THREE.MOUSE.DOLLY, RIGHT: THREE.MOUSE.ROTATE };
  controls.target.set(0, 0, 0.05);

  // Table, grid and the workspace edge (where cubes may stand).
  const table = new THREE.Mesh(new THREE.PlaneGeometry(2 * half, 2 * half),
    new THREE.MeshLambertMaterial({ color: 0xd9c9a8 }));
  world.add(table);
  const grid = new THREE.GridHelper(2 * half, Math.round(2 * half / 0.05), 0xb8a98a, 0xc9bb9c);
  grid.rotation.x = Math.PI / 2;
  grid.position.z = 0.0005;
  world.add(grid);
  const w = spec.workspace_half;
  world.add(polyline([[-w, -w, 0.001], [w, -w, 0.001], [w, w, 0.001], [-w, w, 0.001], [-w, -w, 0.001]],
    Array(5).fill(new THREE.Color(0x6b5a3a)), 1));

  const cubes = new THREE.Group(), gripper = new THREE.Group(), batch = new THREE.Group();
  const uncond = new THREE.Group(), stroke = new THREE.Group(), drawing = new THREE.Group(), trace = new THREE.Group();
  world.add(cubes, gripper, batch, uncond, stroke, drawing, trace);

  // The gripper: a palm and two fingers around its grasp point, from the scene's geometry.
  for (const b of spec.gripper) {
    const m = new THREE.Mesh(new THREE.BoxGeometry(2 * b.half[0], 2 * b.half[1], 2 * b.half[2]),
      new THREE.MeshLambertMaterial({ color: 0x9a9aa6, transparent: true, opacity: 0.8 }));
    m.position.set(...b.offset);
    gripper.add(m);
  }
  const marker = new THREE.Mesh(new THREE.SphereGeometry(0.006, 12, 8), new THREE.MeshBasicMaterial({ color: 0xe00000 }));
  gripper.add(marker);

  function setCubes(list) {
    disposeGroup(cubes);
    const s = 2 * spec.cube_half;
    for (const c of list) {
      const box = new THREE.BoxGeometry(s, s, s);
      const m = new THREE.Mesh(box, new THREE.MeshLambertMaterial({ color: c.color }));
      m.position.set(c.pos[0], c.pos[1], c.pos[2]);
      m.add(new THREE.LineSegments(new THREE.EdgesGeometry(box), new THREE.LineBasicMaterial({ color: 0x222222 })));
      cubes.add(m);
    }
  }

  function setGripper(p, closed) {
    gripper.visible = !!p;
    if (p) gripper.position.set(p[0], p[1], p[2]);
    marker.material.color.set(closed ? 0x000000 : 0xe00000);
  }

  // A batch: result.actions (B, T, >= 3); result.collision_steps[i] lists the colliding steps
  // of plan i; result.best is the executed one.
  function drawBatchInto(group, result, { faint = false } = {}) {
    disposeGroup(group);
    if (!result) return 0;
    let n = 0;
    result.actions.forEach((traj, i) => {
      const pts = traj.map((a) => [a[0], a[1], a[2]]);
      if (pts.some((p) => !p.every(Number.isFinite))) return;
      const hit = result.collision_steps[i] && result.collision_steps[i].length > 0;
      const colors = pts.map((_, t) => {
        const c = faint ? new THREE.Color(0x8c8c8c) : timeColor(t / Math.max(1, pts.length - 1));
        return hit && !faint ? c.lerp(new THREE.Color(0x202020), 0.65) : c;
      });
      group.add(polyline(pts, colors, faint ? 0.35 : (hit ? 0.55 : 0.8)));
      if (!faint && i === result.best) group.add(tube(pts, 0.0025, hit ? 0x303030 : 0x7a00a0, 0.9));
      n++;
    });
    return n;
  }

  function setStroke(points) {
    disposeGroup(stroke);
    if (points && points.length > 1 && points[0].length >= 3) stroke.add(tube(points, 0.003, 0x0a8f3c, 0.85));
    return stroke.children.length;
  }

  function setDrawing(points) {
    disposeGroup(drawing);
    if (points && points.length > 1)
      drawing.add(tube(points.map((p) => [p[0], p[1], 0.002]), 0.002, 0x0a8f3c, 0.5));
  }

  function setTrace(points) {
    disposeGroup(trace);
    if (points && points.length > 1) trace.add(tube(points, 0.002, 0x111111, 0.9));
  }

  const views = {
    orbit: () => { camera.position.set(0.42, -0.58, 0.4); },
    top: () => { camera.position.set(0, -0.0001, 0.85); },
    side: () => { camera.position.set(0, -0.8, 0.12); },
  };
  function setCamera(name) {
    (views[name] || views.orbit)();
    controls.target.set(0, 0, name === "side" ? 0.08 : 0.03);
    camera.lookAt(controls.target);
    controls.update();
    render();
  }

  function render() { renderer.render(world, camera); }
  controls.addEventListener("change", render);

  // Pointer on the table: drag draws, click moves the gripper.
  const ray = new THREE.Raycaster(), plane = new THREE.Plane(UP, 0), hitPoint = new THREE.Vector3();
  function onTable(e) {
    const r = renderer.domElement.getBoundingClientRect();
    const ndc = new THREE.Vector2(((e.clientX - r.left) / r.width) * 2 - 1, -((e.clientY - r.top) / r.height) * 2 + 1);
    ray.setFromCamera(ndc, camera);
    return ray.ray.intersectPlane(plane, hitPoint) ? [hitPoint.x, hitPoint.y] : null;
  }
  let gesture = null;
  renderer.domElement.addEventListener("contextmenu", (e) => e.preventDefault());
  renderer.domElement.addEventListener("pointerdown", (e) => {
    if (e.button !== 0) return;
    const p = onTable(e);
    if (!p) return;
    renderer.domElement.setPointerCapture(e.pointerId);
    gesture = { pts: [p], x: e.clientX, y: e.clientY, moved: 0 };
    if (handlers.onBegin) handlers.onBegin();
  });
  renderer.domElement.addEventListener("pointermove", (e) => {
    if (!gesture) return;
    const p = onTable(e);
    if (!p) return;
    gesture.moved = Math.max(gesture.moved, Math.hypot(e.clientX - gesture.x, e.clientY - gesture.y));
    const last = gesture.pts[gesture.pts.length - 1];
    if (Math.hypot(p[0] - last[0], p[1] - last[1]) < 0.002) return;
    gesture.pts.push(p);
    setDrawing(gesture.pts);
    render();
    if (handlers.onDrawing) handlers.onDrawing(gesture.pts);
  });
  renderer.domElement.addEventListener("pointerup", (e) => {
    if (!gesture) return;
    const g = gesture; gesture = null;
    const p = onTable(e);
    if (p && (g.pts.length === 1 || Math.hypot(p[0] - g.pts[g.pts.length - 1][0], p[1] - g.pts[g.pts.length - 1][1]) >= 0.002))
      g.pts.push(p);
    if (g.moved < CLICK_PX) { if (handlers.onClick) handlers.onClick(g.pts[0]); }
    else if (handlers.onStroke) handlers.onStroke(g.pts);
  });

  // Where a scene point lands on the canvas, in CSS pixels (what a test's pointer aims at).
  function project(p) {
    const v = new THREE.Vector3(p[0], p[1], p[2]).project(camera);
    const r = renderer.domElement.getBoundingClientRect();
    return [r.left + (v.x + 1) / 2 * r.width, r.top + (1 - v.y) / 2 * r.height];
  }

  setCubes(scene.cubes || []);
  setGripper(scene.default_start, false);
  setCamera("orbit");
  return {
    canvas: renderer.domElement,
    setScene(desc) { scene = desc; setCubes(desc.cubes || []); setGripper(desc.default_start, false); render(); },
    setCubes(list) { setCubes(list); render(); },
    setGripper(p, closed) { setGripper(p, closed); render(); },
    setBatch(result, unconditional) {
      const n = drawBatchInto(batch, result);
      drawBatchInto(uncond, unconditional && unconditional !== result ? unconditional : null, { faint: true });
      render();
      return n;
    },
    setStroke(points) { const n = setStroke(points); render(); return n; },
    setDrawing(points) { setDrawing(points); render(); },
    setTrace(points) { setTrace(points); render(); },
    setCamera,
    project,
    counts() {
      return { samples: batch.children.filter((o) => o.isLine).length, unconditional: uncond.children.length,
        stroke: stroke.children.length, drawing: drawing.children.length, cubes: cubes.children.length,
        trace: trace.children.length };
    },
    render,
  };
}
