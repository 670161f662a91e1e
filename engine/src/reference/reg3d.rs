//! CPU twin of `reg3d`: L_3D = (1/(m k)) Σ_i Σ_{j∈kNN(i)} Σ_c p_ic (log(p_ic + ε) − log(p_jc + ε))
//! with p = softmax_c(cos(f, e_c)), and its gradient with respect to every feature (f64).

const EPS_LOG: f64 = 1e-10;
const EPS_NORM: f64 = 1e-8;

/// Code probabilities of one feature vector.
pub fn probs(f: &[f64], codebook: &[f64], codes: usize) -> Vec<f64> {
    let d = f.len();
    let nf = f.iter().map(|x| x * x).sum::<f64>().sqrt().max(EPS_NORM);
    let z: Vec<f64> = (0..codes)
        .map(|c| {
            let e = &codebook[c * d..(c + 1) * d];
            let ne = e.iter().map(|x| x * x).sum::<f64>().sqrt().max(EPS_NORM);
            f.iter().zip(e).map(|(a, b)| a * b).sum::<f64>() / (nf * ne)
        })
        .collect();
    let mx = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let s: f64 = z.iter().map(|v| (v - mx).exp()).sum();
    z.iter().map(|v| (v - mx).exp() / s).collect()
}

/// (L_3D, ∂(λ L_3D)/∂features [N][D]) for `indices` [m][1 + k] (sample, then neighbours).
pub fn loss_grad(
    features: &[f32],
    d: usize,
    codebook: &[f32],
    codes: usize,
    indices: &[u32],
    k: usize,
    lambda: f64,
) -> (f64, Vec<f64>) {
    let cb: Vec<f64> = codebook.iter().map(|&x| x as f64).collect();
    let feat = |i: u32| -> Vec<f64> {
        features[i as usize * d..(i as usize + 1) * d]
            .iter()
            .map(|&x| x as f64)
            .collect()
    };
    let m = indices.len() / (k + 1);
    let scale = lambda / (m as f64 * k as f64);
    let mut grad = vec![0f64; features.len()];
    let mut loss = 0.0;
    for s in 0..m {
        let idx = &indices[s * (k + 1)..(s + 1) * (k + 1)];
        let f: Vec<Vec<f64>> = idx.iter().map(|&i| feat(i)).collect();
        let p: Vec<Vec<f64>> = f.iter().map(|v| probs(v, &cb, codes)).collect();
        let mut g = vec![vec![0f64; codes]; k + 1];
        for c in 0..codes {
            let l0 = (p[0][c] + EPS_LOG).ln();
            for j in 1..=k {
                let lj = (p[j][c] + EPS_LOG).ln();
                loss += p[0][c] * (l0 - lj);
                g[0][c] += scale * (l0 - lj + p[0][c] / (p[0][c] + EPS_LOG));
                g[j][c] = -scale * p[0][c] / (p[j][c] + EPS_LOG);
            }
        }
        for v in 0..=k {
            let pg: f64 = (0..codes).map(|c| p[v][c] * g[v][c]).sum();
            let gz: Vec<f64> = (0..codes).map(|c| p[v][c] * (g[v][c] - pg)).collect();
            let nf = f[v].iter().map(|x| x * x).sum::<f64>().sqrt().max(EPS_NORM);
            for c in 0..codes {
                let e = &cb[c * d..(c + 1) * d];
                let ne = e.iter().map(|x| x * x).sum::<f64>().sqrt().max(EPS_NORM);
                let z = f[v].iter().zip(e).map(|(a, b)| a * b).sum::<f64>() / (nf * ne);
                for dd in 0..d {
                    grad[idx[v] as usize * d + dd] +=
                        gz[c] * (e[dd] / (ne * nf) - z * f[v][dd] / (nf * nf));
                }
            }
        }
    }
    (loss / (m as f64 * k as f64), grad)
}
