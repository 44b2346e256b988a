//! Running mean and variance (parallel Welford merge), for observation and value normalisation.

/// Running statistics of a vector quantity.
#[derive(Clone, Debug, PartialEq)]
pub struct RunningMeanStd {
    /// Mean per feature.
    pub mean: Vec<f64>,
    /// Variance per feature.
    pub var: Vec<f64>,
    /// Number of samples merged so far.
    pub count: f64,
}

impl RunningMeanStd {
    /// Statistics of `size` features, starting at mean 0, variance 1 and no samples.
    pub fn new(size: usize) -> Self {
        RunningMeanStd {
            mean: vec![0.0; size],
            var: vec![1.0; size],
            count: 0.0,
        }
    }

    /// Number of features.
    pub fn size(&self) -> usize {
        self.mean.len()
    }

    /// Merges a batch of rows (`data.len()` a multiple of the feature count).
    pub fn update(&mut self, data: &[f32]) {
        let n = self.size();
        let rows = data.len() / n;
        if rows == 0 {
            return;
        }
        for j in 0..n {
            let (mut m, mut m2) = (0.0f64, 0.0f64);
            for r in 0..rows {
                m += data[r * n + j] as f64;
            }
            m /= rows as f64;
            for r in 0..rows {
                let d = data[r * n + j] as f64 - m;
                m2 += d * d;
            }
            let batch_var = m2 / rows as f64;
            let total = self.count + rows as f64;
            let delta = m - self.mean[j];
            let new_mean = self.mean[j] + delta * rows as f64 / total;
            let merged = self.var[j] * self.count
                + batch_var * rows as f64
                + delta * delta * self.count * rows as f64 / total;
            self.mean[j] = new_mean;
            self.var[j] = merged / total;
        }
        self.count += rows as f64;
    }

    /// `(x - mean) / sqrt(var + eps)` in place, clamped to `±clamp`.
    pub fn normalize(&self, data: &mut [f32], clamp: f32) {
        let n = self.size();
        for (i, v) in data.iter_mut().enumerate() {
            let j = i % n;
            let y = ((*v as f64 - self.mean[j]) / (self.var[j] + 1e-5).sqrt()) as f32;
            *v = y.clamp(-clamp, clamp);
        }
    }

    /// Inverse of [`RunningMeanStd::normalize`] (without the clamp).
    pub fn denormalize(&self, data: &mut [f32]) {
        let n = self.size();
        for (i, v) in data.iter_mut().enumerate() {
            let j = i % n;
            *v = (*v as f64 * (self.var[j] + 1e-5).sqrt() + self.mean[j]) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merged_batches_equal_the_statistics_of_all_rows() {
        let data: Vec<f32> = (0..200)
            .map(|i| ((i * 37) % 23) as f32 * 0.5 - 3.0)
            .collect();
        let mut a = RunningMeanStd::new(2);
        a.update(&data[..60]);
        a.update(&data[60..]);
        let mut b = RunningMeanStd::new(2);
        b.update(&data);
        for j in 0..2 {
            assert!((a.mean[j] - b.mean[j]).abs() < 1e-9);
            assert!((a.var[j] - b.var[j]).abs() < 1e-9);
        }
        let col0: Vec<f64> = data.iter().step_by(2).map(|v| *v as f64).collect();
        let mean = col0.iter().sum::<f64>() / col0.len() as f64;
        assert!((b.mean[0] - mean).abs() < 1e-9);
    }
}
