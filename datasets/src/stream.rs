//! A scene stream: while the caller works on scene i, a background thread maps, verifies and
//! prepares scene i + 1 (e.g. copies its views into staging memory for upload). A rendezvous
//! channel hands scenes over, so at most two scenes (the current one and the next) are mapped
//! at any time and resident memory does not grow with the number of scenes.

use std::path::PathBuf;
use std::sync::mpsc::{sync_channel, Receiver};
use std::thread::JoinHandle;

use crate::container::{ReadOptions, SceneFile};
use crate::error::Result;

/// One scene handed out by a [`SceneStream`].
#[derive(Debug)]
pub struct StreamItem<T> {
    /// Position in the stream's path list.
    pub index: usize,
    pub scene: SceneFile,
    /// What the stream's `prepare` function returned for this scene.
    pub staged: T,
}

/// Iterator over scenes, prepared one ahead on a background thread. A scene that fails to
/// open yields `Err` in its place and the stream goes on with the next one.
pub struct SceneStream<T> {
    rx: Option<Receiver<Result<StreamItem<T>>>>,
    worker: Option<JoinHandle<()>>,
    len: usize,
}

impl<T: Send + 'static> SceneStream<T> {
    /// Streams `paths` in order. `prepare` runs on the background thread for each scene after
    /// it is opened with `opts` (verification reads, and so pages in, the whole file).
    pub fn new<F>(paths: Vec<PathBuf>, opts: ReadOptions, mut prepare: F) -> SceneStream<T>
    where
        F: FnMut(&SceneFile) -> T + Send + 'static,
    {
        let len = paths.len();
        // Capacity 0: the worker blocks in `send` with the next scene ready until the consumer
        // asks for it.
        let (tx, rx) = sync_channel(0);
        let worker = std::thread::Builder::new()
            .name("sago-scene-stream".into())
            .spawn(move || {
                for (index, path) in paths.into_iter().enumerate() {
                    let item = SceneFile::open_with(&path, opts).map(|scene| {
                        scene.prefetch();
                        let staged = prepare(&scene);
                        StreamItem {
                            index,
                            scene,
                            staged,
                        }
                    });
                    if tx.send(item).is_err() {
                        break;
                    }
                }
            })
            .ok();
        SceneStream {
            rx: Some(rx),
            worker,
            len,
        }
    }
}

impl SceneStream<()> {
    /// Streams `paths`, only opening (and verifying) each scene ahead of use.
    pub fn open(paths: Vec<PathBuf>) -> SceneStream<()> {
        SceneStream::new(paths, ReadOptions::default(), |_| ())
    }
}

impl<T> SceneStream<T> {
    /// Number of scenes the stream was given.
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl<T> Iterator for SceneStream<T> {
    type Item = Result<StreamItem<T>>;
    fn next(&mut self) -> Option<Self::Item> {
        match self.rx.as_ref()?.recv() {
            Ok(item) => Some(item),
            Err(_) => {
                self.rx = None;
                None
            }
        }
    }
}

impl<T> Drop for SceneStream<T> {
    fn drop(&mut self) {
        // Closing the receiver makes the worker's next send fail, so it stops.
        self.rx = None;
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}
