#!/usr/bin/env bash
# Rebuilds the page's 3-D library, src/itps_jax/app/static/three.min.js: three.js (MIT, three.js
# authors) and its OrbitControls, only the parts the page imports, bundled and minified into one
# ES module by esbuild. Needs npm (the package registry) and nothing else.
#
#   bash scripts/vendor_three.sh [VERSION]     # default 0.187.0
set -euo pipefail
VERSION=${1:-0.187.0}
cd "$(dirname "$0")/.."
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
(cd "$work" && npm pack --silent "three@$VERSION" >/dev/null && tar -xzf "three-$VERSION.tgz")
cat > "$work/entry.js" <<JS
export { AmbientLight, BoxGeometry, BufferGeometry, CatmullRomCurve3, Color, DirectionalLight, EdgesGeometry,
  Float32BufferAttribute, GridHelper, Group, Line, LineBasicMaterial, LineSegments, Mesh, MeshBasicMaterial,
  MeshLambertMaterial, OrthographicCamera, PerspectiveCamera, Plane, PlaneGeometry, Raycaster, Scene, SphereGeometry,
  TubeGeometry, Vector2, Vector3, WebGLRenderer, MOUSE } from "three";
export { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
JS
mkdir -p "$work/node_modules" && mv "$work/package" "$work/node_modules/three"
out=src/itps_jax/app/static/three.min.js
{
  echo "/* three.js ${VERSION} and OrbitControls (https://threejs.org), MIT licence, Copyright (c) 2010-2026 three.js"
  echo "   authors; the licence is three.LICENSE.txt beside this file. Bundled by scripts/vendor_three.sh. */"
  (cd "$work" && npx --yes esbuild@0.28.2 entry.js --bundle --minify --format=esm --legal-comments=none --log-level=warning)
} > "$out.tmp"
mv "$out.tmp" "$out"
cp "$work/node_modules/three/LICENSE" src/itps_jax/app/static/three.LICENSE.txt
echo "wrote $out ($(wc -c < "$out") bytes)"
