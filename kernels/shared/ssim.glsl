// Constants of the photometric loss: SSIM with an 11×11 Gaussian window (σ = 1.5),
// separable, zero padding; C1 = 0.01², C2 = 0.03².
const int SSIM_RADIUS = 5;
const float SSIM_SIGMA = 1.5;
const float SSIM_C1 = 0.0001;
const float SSIM_C2 = 0.0009;

// Normalised tap k ∈ [−5, 5] of the 1D window.
float ssim_tap(int k) {
    float s = 0.0;
    for (int j = -SSIM_RADIUS; j <= SSIM_RADIUS; j++) {
        s += exp(-float(j * j) / (2.0 * SSIM_SIGMA * SSIM_SIGMA));
    }
    return exp(-float(k * k) / (2.0 * SSIM_SIGMA * SSIM_SIGMA)) / s;
}
